"""The height of the ground a vehicle stands on, for the aids that apply on the ground or
off it only (the rotor drag fuses airborne, the zero-velocity update on the ground).

It starts as the INS height at the first alignment, and follows the INS height whenever
the vehicle is at rest (a still IMU sample, the INS velocity a vehicle's at rest, the
height aided) no higher than ``HOVER_MIN_M`` above it. Above that, a vehicle at rest is
hovering: an IMU cannot tell a still hover from standing. Why it follows:

- one fix's height can be metres off. The shared tlog aligns on a fresh receiver's first
  3D fix (4 satellites), 9 m above the heights of the next minutes on the ground: with the
  ground at that fix the drag model judged the copter's flight "on the ground";
- a vehicle lands where it likes, and a re-alignment in a still hover (the loiter log's,
  after its gap) is not at ground height: the ground is kept through re-alignments.
"""
from __future__ import annotations

HOVER_MIN_M = 1.0       # at rest more than this above the ground: hovering


class GroundHeight:
    """Ground height (m, as the INS height)."""

    def __init__(self, h_m: float):
        """``h_m``: the INS height at the first alignment."""
        self.h_m = float(h_m)

    def push(self, h_ins_m: float, at_rest: bool) -> None:
        """One IMU sample. ``at_rest``: the sample passes the alignment's stationarity
        test, the INS velocity is a vehicle's at rest and its height is aided."""
        if at_rest and h_ins_m < self.h_m + HOVER_MIN_M:
            self.h_m = float(h_ins_m)
