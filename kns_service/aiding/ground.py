"""The height of the ground a vehicle stands on, for the aids that apply on the ground or
off it only (the rotor drag fuses airborne, the zero-velocity update on the ground).

Aligned at rest, the ground starts at the INS height there. It moves to the INS height
whenever the vehicle is at rest (a still IMU sample, the INS speed below REST_SPEED_MPS,
the height aided) no higher than HOVER_MIN_M above it: up or down until the vehicle
first moves (the aligning fix's height can be metres off, and the INS height converges
as fixes are fused), down only after that. Above HOVER_MIN_M a vehicle at rest is
hovering: an IMU cannot tell a still hover from standing. Below the ground it cannot
be, so the ground was too high: GNSS heights wander by metres over a flight (the loiter
log's copter hovered 3.6 m below its take-off height after its gap). Up would let a slow
climb carry the ground along. The ground is kept through re-alignments: one made in a
still hover (that log's, after the gap) is not at ground height.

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
        Aligned in motion the vehicle may be flying at any height, and a still hover is
        no proof of standing: the ground is unknown (below everything: airborne) for good."""
        self.h_m = float(h_m) if known else -np.inf
        self.moved = False            # the IMU has moved since the alignment

    def push(self, h_ins_m: float, imu_still: bool, at_rest: bool) -> None:
        """One IMU sample: ``imu_still`` by the alignment's stationarity test; ``at_rest``:
        still, the INS speed below REST_SPEED_MPS, its height aided. At rest no higher
        than HOVER_MIN_M above the ground, the ground is the INS height. Until the
        vehicle first moves, up or down (the aligning fix's height converging); after
        that, down only: a vehicle at rest below the ground says the ground is lower
        (GNSS heights wander by metres in a flight), while up would let a slow climb
        carry the ground with it."""
        self.moved |= not imu_still
        if (at_rest and h_ins_m < self.h_m + HOVER_MIN_M
                and (not self.moved or h_ins_m < self.h_m)):
            self.h_m = float(h_ins_m)
