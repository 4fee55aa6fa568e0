"""The height of the ground a vehicle stands on, for the aids that apply on the ground or
off it only (the rotor drag fuses airborne, the zero-velocity update on the ground).

Aligned at rest, the ground is the INS height there, and it follows the INS height
whenever the vehicle is at rest again (a still IMU sample, the INS speed below
REST_SPEED_MPS, the height aided) no higher than HOVER_MIN_M above it. Above that, a
vehicle at rest is hovering: an IMU cannot tell a still hover from standing. It is kept
through re-alignments: one made in a still hover (the loiter log's, after its gap) is not
at ground height. Why it follows: the aligning fix's height can be metres off, and the
INS height converges as fixes are fused; and a vehicle lands where it likes.

Aligned in motion, the vehicle may be flying at any height, and a still hover is no proof
of standing: the ground is unknown, below everything, and the vehicle airborne. The
shared tlog aligns in motion (carried by hand at its first 3D fix, 4 satellites, 9 m
above the heights of the following minutes): with that fix as the ground, its flights
looked landed to the drag model (353 drag updates over the log).
"""
from __future__ import annotations

import numpy as np

HOVER_MIN_M = 1.0       # at rest more than this above the ground: hovering
REST_SPEED_MPS = 0.2    # at rest: the INS speed (3-D) below this (a landing descends faster)


class GroundHeight:
    """Ground height (m, as the INS height); -inf where unknown."""

    def __init__(self, h_m: float, known: bool = True):
        """``h_m``: the INS height at the first alignment; ``known``: it was made at rest.
        Aligned in motion the vehicle may be flying at any height: the ground is unknown
        (below everything: airborne) for good, since at rest (a still hover) is then no
        proof of standing."""
        self.h_m = float(h_m) if known else -np.inf

    def push(self, h_ins_m: float, at_rest: bool) -> None:
        """One IMU sample. ``at_rest``: the sample passes the alignment's stationarity
        test, the INS speed is below REST_SPEED_MPS and its height is aided."""
        if at_rest and h_ins_m < self.h_m + HOVER_MIN_M:
            self.h_m = float(h_ins_m)
