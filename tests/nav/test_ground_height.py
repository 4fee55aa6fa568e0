"""The ground height under the vehicle (aiding.ground): at rest near it, the INS height;
up or down before the first motion, down only after it; not a still hover above it,
not a slow climb, not while moving; unknown after an alignment in motion."""
from __future__ import annotations

import numpy as np
import pytest

from kns_service.aiding.ground import HOVER_MIN_M, GroundHeight


def _push(g, heights, at_rest=True, still=True):
    for h in heights:
        g.push(h, still, at_rest)


def test_ground_follows_the_first_rest_then_only_down():
    # GIVEN the aligning fix 9 m above the ground; the INS height converges at rest
    g = GroundHeight(600.0)
    _push(g, np.linspace(600.0, 589.0, 300))
    assert g.h_m == pytest.approx(589.0)
    # WHEN it takes off (moving samples) and hovers still 5 m up
    _push(g, [592.0] * 20, at_rest=False, still=False)
    _push(g, [594.0] * 100)
    # THEN the hover is not ground
    assert g.h_m == pytest.approx(589.0)
    # AND a slow climb from the ground (at rest by speed) does not carry it up
    _push(g, 589.0 + 0.015 * np.arange(600))
    assert g.h_m == pytest.approx(589.0)
    # AND moving samples do not move it
    _push(g, [585.0] * 20, at_rest=False, still=False)
    assert g.h_m == pytest.approx(589.0)
    # AND at rest 2 m below it (GNSS heights wandered) the ground was too high
    _push(g, [587.0] * 10)
    assert g.h_m == pytest.approx(587.0)
    # AND a landing 0.8 m higher is not followed once it has moved (judged airborne)
    _push(g, [587.8] * 10)
    assert g.h_m == pytest.approx(587.0) and 0.8 < HOVER_MIN_M


def test_aligned_in_motion_the_ground_is_unknown():
    # a still hover after an alignment in flight is no ground: airborne throughout
    g = GroundHeight(155.0, known=False)
    _push(g, [152.3] * 600)
    assert g.h_m == -np.inf
