"""Named slices of the error-state vector, assembled from blocks.

Block names used by the error model and the measurement models:

    dr        position error, NED (m)                              3
    dv        velocity error, NED (m/s)                            3
    dv_h      horizontal velocity error N, E (m/s) -- paper model  2
    psi       attitude error psi_n (rad)                           3
    bg        residual gyro bias, body (rad/s)                     3
    ba        residual accelerometer bias, body (m/s^2)            3
    sg, sa    residual gyro / accelerometer scale factor (-)       3 each
    mg        residual gyro misalignment, the off-diagonal elements
              (xy, xz, yx, yz, zx, zy) of the sensing matrix (rad)  6
    tau_gnss  residual GNSS velocity latency (s)                   1
    gnss_pb   GNSS systematic position error, NED (m)              3
    gnss_pc   GNSS correlated position error, 2nd-order shaping
              filter states [x, x'] per NED axis (m, m/s)          6
    gnss_vb   GNSS systematic velocity error, NED (m/s)            3
    gamma     RVS antenna misalignment (rad)                       3
    tau_rvs   residual RVS velocity latency (s)                    1
    k_rvs     residual Doppler scale factor (-)                    1
    wind      residual horizontal wind, N, E (m/s)                 2
    drag_mu   residual rotor-drag coefficient, body x, y (1/s)     2
    drag_c    residual constant specific force of the drag model,
              body x, y (m/s^2)                                    2
    baro_bias residual barometric height bias (m)                  1
    heading_bias residual bias of the autopilot's yaw (rad)        1
"""
from __future__ import annotations

BLOCK_SIZES = {"dr": 3, "dv": 3, "dv_h": 2, "psi": 3, "bg": 3, "ba": 3, "sg": 3, "sa": 3, "mg": 6,
               "tau_gnss": 1, "gnss_pb": 3, "gnss_pc": 6, "gnss_vb": 3, "gamma": 3,
               "tau_rvs": 1, "k_rvs": 1,
               "wind": 2, "drag_mu": 2, "drag_c": 2, "baro_bias": 1,
               "heading_bias": 1}

# Blocks whose dynamics couple through the navigation solution (F varies with it); they
# come first in a layout. The others have constant dynamics and no coupling to these.
INS_BLOCKS = ("dr", "dv", "dv_h", "psi", "bg", "ba", "sg", "sa", "mg")

# INS error blocks: fed back into the navigation solution and reset after each update.
FEEDBACK_BLOCKS = ("dr", "dv", "dv_h", "psi", "bg", "ba", "sg", "sa", "mg", "tau_gnss", "gamma",
                   "tau_rvs", "k_rvs", "wind", "drag_mu", "drag_c", "baro_bias",
                   "heading_bias")


class StateLayout:
    """Ordered blocks of the error state with their slices."""

    def __init__(self, blocks):
        self.blocks = tuple(blocks)
        unknown = [b for b in self.blocks if b not in BLOCK_SIZES]
        if unknown:
            raise ValueError(f"unknown state blocks {unknown}; known: {sorted(BLOCK_SIZES)}")
        if "dv" in self.blocks and "dv_h" in self.blocks:
            raise ValueError("state blocks 'dv' and 'dv_h' exclude each other")
        is_ins = [b in INS_BLOCKS for b in self.blocks]
        if is_ins != sorted(is_ins, reverse=True):
            raise ValueError(f"INS blocks {INS_BLOCKS} must come first, got {self.blocks}")
        self._slices = {}
        i = 0
        for b in self.blocks:
            self._slices[b] = slice(i, i + BLOCK_SIZES[b])
            i += BLOCK_SIZES[b]
        self.n = i
        self.n_ins = sum(BLOCK_SIZES[b] for b in self.blocks if b in INS_BLOCKS)

    def __getitem__(self, block: str) -> slice:
        return self._slices[block]

    def __contains__(self, block: str) -> bool:
        return block in self._slices

    def feedback_indices(self):
        """Indices of the states reset to zero after feedback into the INS."""
        return [i for b in self.blocks if b in FEEDBACK_BLOCKS
                for i in range(self._slices[b].start, self._slices[b].stop)]

    def names(self) -> list[str]:
        """One label per state, e.g. ``dv[1]``."""
        return [f"{b}[{i}]" for b in self.blocks for i in range(BLOCK_SIZES[b])]
