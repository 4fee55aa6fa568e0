"""The ground height under the vehicle (aiding.ground): it follows the INS height while
the vehicle is at rest near it, not in a still hover above it, not while moving."""
from __future__ import annotations

import pytest

import numpy as np

from kns_service.aiding.ground import HOVER_MIN_M, GroundHeight


def test_ground_follows_rest_below_and_near_it_only():
    # GIVEN the first fix 9 m above the ground (a fresh receiver's)
    g = GroundHeight(600.0)
    # WHEN the aided INS height settles at rest on the ground
    for h in (598.0, 594.0, 590.5, 589.2):
        g.push(h, at_rest=True)
    # THEN the ground follows it down
    assert g.h_m == pytest.approx(589.2)
    # AND moving samples (a take-off, a climb) do not move it
    for h in (589.5, 592.0, 600.0):
        g.push(h, at_rest=False)
    assert g.h_m == pytest.approx(589.2)
    # AND a still hover (at rest, 5 m up) is not ground
    g.push(594.2, at_rest=True)
    assert g.h_m == pytest.approx(589.2)
    # AND standing within HOVER_MIN_M of it (the fix's wander, a landing nearby) is
    g.push(589.2 + 0.9 * HOVER_MIN_M, at_rest=True)
    assert g.h_m == pytest.approx(589.2 + 0.9 * HOVER_MIN_M)


def test_aligned_in_motion_the_ground_is_unknown():
    # a still hover after an alignment in flight is no ground: airborne throughout
    g = GroundHeight(155.0, known=False)
    for h in (155.2, 152.3, 152.3):
        g.push(h, at_rest=True)
    assert g.h_m == -np.inf
