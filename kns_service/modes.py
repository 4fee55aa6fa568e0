"""Which aiding source is fused now: the mode machine, apart from the fusion math.

Modes: ``align`` (waiting for a stationary levelling window, an in-motion alignment or
an initial position; again after the attitude was lost),
``inertial`` (free inertial coasting, covariance growing honestly), ``gnss`` (SINS+GNSS,
priority), ``rvs`` (SINS+RVS when GNSS is invalid or absent longer than its timeout).
Every transition is recorded with its time and reason.
"""
from __future__ import annotations

from dataclasses import dataclass

from .configschema import param

MODES = ("align", "inertial", "gnss", "rvs")


@dataclass(frozen=True)
class ModeConfig:
    """Timeouts of the mode logic."""

    gnss_timeout_s: float = param(3.0, min=0.1, max=60.0, unit="s",
                                  doc="GNSS invalid or absent this long -> leave GNSS mode")
    rvs_timeout_s: float = param(1.0, min=0.05, max=60.0, unit="s",
                                 doc="RVS invalid or absent this long -> inertial")


@dataclass(frozen=True)
class Transition:
    """One mode change."""

    t_s: float
    old: str
    new: str
    reason: str


class ModeController:
    """Mode from the freshness of the aiding sources; GNSS has priority over RVS."""

    def __init__(self, cfg: ModeConfig):
        self.cfg = cfg
        self.mode = "align"
        self.transitions: list[Transition] = []
        self.last_gnss_s: float | None = None
        self.last_rvs_s: float | None = None
        self.last_gnss_rejected_s: float | None = None
        self._gnss_rejected_why = ""
        self._gnss_spoofed = False
        self.inertial_aid = ""       # what still aids the inertial mode (named in the reason)

    def _set(self, t_s: float, new: str, reason: str) -> None:
        if new != self.mode:
            self.transitions.append(Transition(t_s, self.mode, new, reason))
            self.mode = new

    def aligned(self, t_s: float, how: str) -> None:
        self._set(t_s, "inertial", f"aligned ({how})")

    def realigning(self, t_s: float, why: str) -> None:
        """The attitude is lost: back to ``align`` until the vehicle is aligned again."""
        self._set(t_s, "align", f"re-aligning: {why}")

    def gnss_fused(self, t_s: float) -> None:
        self.last_gnss_s = t_s
        self._gnss_spoofed = False
        if self.mode in ("inertial", "rvs"):
            self._set(t_s, "gnss", "GNSS valid")

    def gnss_rejected(self, t_s: float, why: str = "") -> None:
        """A valid GNSS fix was there but not fused (the innovation gate; ``why`` more)."""
        self.last_gnss_rejected_s = t_s
        self._gnss_rejected_why = why
        self._gnss_spoofed = False

    def gnss_refused(self, t_s: float, why: str) -> None:
        """A valid GNSS fix refused: the receiver is suspected of being spoofed (``why``)."""
        first = not self._gnss_spoofed
        self.gnss_rejected(t_s, why)
        self._gnss_spoofed = True
        if self.mode == "gnss":             # known refused: no need to wait for the timeout
            new = "rvs" if self._rvs_fresh(t_s) else "inertial"
            self._set(t_s, new, self._gnss_lapse(t_s) + ("" if new == "rvs" else self._aid()))
        elif first and self.mode in ("rvs", "inertial"):
            # GNSS already left (rejected): the reason is now known -- a transition to the
            # same mode records it
            self.transitions.append(Transition(t_s, self.mode, self.mode, self._gnss_lapse(t_s)))

    def _gnss_lapse(self, t_s: float) -> str:
        """Why GNSS is not fused: rejected while present, or absent / invalid."""
        rejected = (self.last_gnss_rejected_s is not None
                    and t_s - self.last_gnss_rejected_s <= self.cfg.gnss_timeout_s)
        if rejected and self._gnss_spoofed:
            return f"gnss spoofing suspected: {self._gnss_rejected_why}"
        if rejected:
            why = f": {self._gnss_rejected_why}" if self._gnss_rejected_why else ""
            return f"GNSS rejected by the innovation gate > {self.cfg.gnss_timeout_s:g} s{why}"
        return f"GNSS absent or invalid > {self.cfg.gnss_timeout_s:g} s"

    def rvs_fused(self, t_s: float) -> None:
        self.last_rvs_s = t_s
        if self.mode == "inertial" and not self._gnss_fresh(t_s):
            self._set(t_s, "rvs", "RVS valid, no GNSS")

    def _gnss_fresh(self, t_s: float) -> bool:
        return self.last_gnss_s is not None and t_s - self.last_gnss_s <= self.cfg.gnss_timeout_s

    def _rvs_fresh(self, t_s: float) -> bool:
        return self.last_rvs_s is not None and t_s - self.last_rvs_s <= self.cfg.rvs_timeout_s

    def tick(self, t_s: float) -> None:
        """Time passes: leave a mode whose source went quiet."""
        if self.mode == "gnss" and not self._gnss_fresh(t_s):
            if self._rvs_fresh(t_s):
                self._set(t_s, "rvs", self._gnss_lapse(t_s))
            else:
                self._set(t_s, "inertial", f"{self._gnss_lapse(t_s)}, no RVS{self._aid()}")
        elif self.mode == "rvs" and not self._rvs_fresh(t_s):
            self._set(t_s, "inertial",
                      f"RVS absent or invalid > {self.cfg.rvs_timeout_s:g} s{self._aid()}")

    def _aid(self) -> str:
        return f"; {self.inertial_aid}" if self.inertial_aid else ""
