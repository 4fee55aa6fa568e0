"""Time alignment: every source's device clock onto the fusion timeline, a reorder window
so that samples reach the fusion core in valid-time order, and the output predictor that
carries the (delayed) solution forward to the newest IMU sample.

Clocks and the timeline
-----------------------
- The **fusion timeline** is the primary IMU's device time (s), plus a constant ``epoch_s``
  that changes only when that clock restarts, so the timeline never runs backwards. The
  mechanization integrates over the samples' own ``dt_s``, so the timeline runs at the
  vehicle's pace whatever the clock rates of the link (``kns emulate --speedup K``).
- Every **clock domain** (inputs naming the same ``clock`` share one) has a
  :class:`ClockModel` mapping device time to the daemon's monotonic clock,
  ``t_mono = y_c + b (t_dev - x_c) + rise (t_last - y_c)``: the rate ``b`` (monotonic s per
  device s) by exponentially forgetting least squares on all (device time, receive time)
  pairs; the offset by the lower envelope of the receive times, anchored on the fastest
  recent sample ``(x_c, y_c)`` and allowed to rise slowly (a delay can only add time).
- A sample of another domain reaches the timeline through the monotonic clock:
  ``t = P.to_device(D.to_mono(t_dev)) + epoch_s`` with ``P`` the primary IMU's domain; a
  sample of the primary domain maps exactly, ``t = t_dev + epoch_s``. Then the input's
  configured latency for its kind is subtracted.
- MAVLink ``TIMESYNC`` replies give two-way offsets of the flight controller's clock
  (:class:`TimesyncEstimator`); when they agree with the FC link's receive-time model they
  also anchor its offset (a two-way sample has no transport delay).

Reorder window
--------------
Samples wait in a heap keyed by their fusion time and are released once the newest primary
IMU sample is ``reorder_window_s`` (monotonic) ahead of them. A sample arriving behind the
core keeps its own time (the measurement models read the INS history at it) when it is
less than ``late_fuse_max_s`` (fusion s) and ``late_drop_s`` (monotonic) late, else it is
dropped; both are counted.

Everything here is pure computation on the times handed in (no clock reads), so the live
daemon and ``kns replay`` make the same decisions from the same input.
"""
from __future__ import annotations

import heapq
import logging
import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from drivers.samples import ImuSample, TimeSync

from .nav.attitude import quat_mul4, rotate4, rotvec_quat4
from .nav.earth import OMEGA_IE_RADPS, gravity_scalar_mps2, radii_scalar_m

log = logging.getLogger(__name__)

FLOOR_FIT_MIN_BINS = 3        # closed bins before the rate is fitted on the delay floor


class ClockModel:
    """Device clock -> monotonic clock of one clock domain (see the module docstring).

    The rate: exponentially forgetting least squares on every pair at first; once the pairs
    span ``FLOOR_FIT_MIN_BINS`` bins of ``bin_s`` (monotonic), least squares on the fastest
    pair of each of the last ``tau_s / bin_s`` bins -- a slope of the delay floor, which a
    receiver falling behind for a while (delays growing, then draining) does not tilt.

    ``tau_s``: memory of the rate fit, monotonic s; ``rise_s_per_s``: how
    fast the envelope may rise; ``jump_s``: the restart tolerance (monotonic s, see
    :meth:`observe`); ``rate0``: the rate assumed until the samples span ``min_span_s`` of
    device time.

    A restart is declared from the device clock itself, never from lateness: the device
    time going back by more than ``jump_s``, or a sample arriving more than ``jump_s``
    earlier than the envelope predicts for its device time (``envelope(x) - y > jump_s``:
    the device clock was set forward). A sample that arrives late -- a stalled link, a
    starved process, kernel buffering, then a burst -- only sits above the envelope; one
    that arrives earlier than the envelope predicts becomes its new anchor.
    """

    def __init__(self, name: str, *, tau_s: float = 30.0, rise_s_per_s: float = 1e-4,
                 jump_s: float = 1.0, rate0: float = 1.0, min_span_s: float = 0.05,
                 bin_s: float = 0.5) -> None:
        self.name = name
        self.tau_s = tau_s
        self.bin_s = bin_s
        self._n_bins = max(4, int(round(tau_s / bin_s)))
        self.rise_s_per_s = rise_s_per_s
        self.jump_s = jump_s
        self.min_span_s = min_span_s
        self.rate = rate0                # monotonic s per device s
        self.restarts = 0
        self.observations = 0
        self._rate_fitted = False
        self._start(None)

    def _start(self, first: tuple[float, float] | None) -> None:
        self._x0 = self._y0 = 0.0
        self._n = 0
        self._w = self._mx = self._my = self._cxx = self._cxy = 0.0
        self._x_max = -math.inf
        self._y_last = 0.0
        self._xc = self._yc = 0.0
        self._bins: deque = deque(maxlen=self._n_bins)   # fastest (x, y) of each closed bin
        self._bin_start = 0.0
        self._bin_best: tuple[float, float] | None = None
        if first is not None:
            self._x0, self._y0 = first

    @property
    def ready(self) -> bool:
        """Whether the model has seen a sample since it (re)started."""
        return self._n > 0

    def _envelope(self, x: float) -> float:
        """Envelope at device x (relative), at the latest receive time (relative)."""
        return self._yc + self.rate * (x - self._xc) + self.rise_s_per_s * (self._y_last - self._yc)

    def observe(self, t_dev_s: float, t_mono_s: float) -> bool:
        """One (device time, receive time) pair; True if it restarted the model."""
        self.observations += 1
        restarted = False
        if self._n:
            x, y = t_dev_s - self._x0, t_mono_s - self._y0
            step = x - self._x_max
            # against the envelope, not against the arrival of the newest device time: that
            # one may itself have come late (a receiver's stale fix sent on resuming after
            # an outage), and the next on-time sample would look like a jump ahead
            unexplained = self._envelope(x) - y
            why = ("went back" if step < -self.jump_s / self.rate
                   else "jumped ahead of its receive times" if unexplained > self.jump_s
                   else "")
            if why:
                self.restarts += 1
                restarted = True
                log.warning("clock %s: device time %s (%+.3f s device, %+.3f s unexplained by "
                            "the receive times); restarting its clock model", self.name, why,
                            step, unexplained)
        if not self._n or restarted:
            self._start((t_dev_s, t_mono_s))
        x, y = t_dev_s - self._x0, t_mono_s - self._y0
        if len(self._bins) < FLOOR_FIT_MIN_BINS:     # early: least squares on every pair
            dy = y - self._y_last if self._n else 0.0
            lam = math.exp(-dy / self.tau_s) if dy > 0.0 else 1.0
            self._w = lam * self._w + 1.0
            dx = x - self._mx
            self._mx += dx / self._w
            self._my += (y - self._my) / self._w
            self._cxx = lam * self._cxx + dx * (x - self._mx)
            self._cxy = lam * self._cxy + dx * (y - self._my)
            if self._cxx > self.min_span_s ** 2 * self._w / 12.0 and self._cxy > 0.0:
                self.rate = self._cxy / self._cxx
                self._rate_fitted = True
        self._bin(x, y)
        self._y_last = max(self._y_last, y)
        if not self._n or y <= self._envelope(x):
            self._xc, self._yc = x, y
        if x > self._x_max:
            self._x_max = x
        self._n += 1
        return restarted

    def _bin(self, x: float, y: float) -> None:
        """Keep the fastest pair of the current bin; on closing a bin, refit the rate on
        the bins' fastest pairs."""
        best = self._bin_best
        if best is None:
            self._bin_start, self._bin_best = y, (x, y)
            return
        if y - self._bin_start >= self.bin_s:
            self._bins.append(best)
            self._bin_start, self._bin_best = y, (x, y)
            if len(self._bins) >= FLOOR_FIT_MIN_BINS:
                n = len(self._bins)
                mx = sum(p[0] for p in self._bins) / n
                my = sum(p[1] for p in self._bins) / n
                sxx = sum((p[0] - mx) ** 2 for p in self._bins)
                sxy = sum((p[0] - mx) * (p[1] - my) for p in self._bins)
                if sxx > 0.0 and sxy > 0.0:
                    self.rate = sxy / sxx
                    self._rate_fitted = True
        elif y - self.rate * x < best[1] - self.rate * best[0]:
            self._bin_best = (x, y)

    def observe_pair(self, t_dev_s: float, t_mono_s: float) -> None:
        """A two-way (TIMESYNC) pair: device time and the monotonic time it corresponds to.
        It moves the offset anchor when it lies below the envelope; the rate is untouched."""
        if not self._n:
            return
        x, y = t_dev_s - self._x0, t_mono_s - self._y0
        if y <= self._envelope(x):
            self._xc, self._yc = x, y

    def to_mono(self, t_dev_s: float) -> float:
        """Monotonic time (s) of device time ``t_dev_s``."""
        return self._y0 + self._envelope(t_dev_s - self._x0)

    def to_device(self, t_mono_s: float) -> float:
        """Device time (s) of monotonic time ``t_mono_s``."""
        y = t_mono_s - self._y0 - self.rise_s_per_s * (self._y_last - self._yc)
        return self._x0 + self._xc + (y - self._yc) / self.rate

    def summary(self) -> dict:
        """Rate, offset at the anchor and counts, for the health report."""
        return {"rate": self.rate, "rate_fitted": self._rate_fitted,
                "offset_s": (self._y0 + self._yc) - (self._x0 + self._xc),
                "restarts": self.restarts, "observations": self.observations}


@dataclass
class TimesyncEstimator:
    """Two-way MAVLink TIMESYNC with one peer: its clock against our monotonic clock.

    Our request carries ``ts1`` = our monotonic ns; the reply echoes it with ``tc1`` = the
    peer's clock ns, so ``rtt = t_rx - ts1`` and the peer's ``tc1`` corresponds to our
    ``ts1 + rtt/2``."""

    max_rtt_s: float = 0.05
    replies: int = 0
    rejected: int = 0
    offset_s: float = math.nan          # peer clock minus our monotonic clock, s
    rtt_s: float = math.nan

    def reply(self, s: TimeSync) -> tuple[float, float] | None:
        """(peer time s, our monotonic time s) of a reply, or None if unusable."""
        rtt = s.t_rx_s - s.ts1_ns * 1e-9
        if not 0.0 <= rtt <= self.max_rtt_s:
            self.rejected += 1
            return None
        self.replies += 1
        t_peer, t_mono = s.tc1_ns * 1e-9, s.ts1_ns * 1e-9 + 0.5 * rtt
        self.offset_s, self.rtt_s = t_peer - t_mono, rtt
        return t_peer, t_mono


KIND_OF = {"ImuSample": "imu", "GnssFix": "gnss", "RadarAltitude": "radar",
           "DopplerVelocity": "doppler", "AttitudeReference": "attitude", "BaroPressure": "baro"}


@dataclass(frozen=True)
class SourceTiming:
    """What the aligner needs of one input: its clock domain, timestamp use, latencies."""

    domain: str
    receive_timestamps: bool
    latency_s: dict[str, float]


TIMESYNC_WARN_RUN = 3    # inconsistent TIMESYNC replies in a row before a warning


class TimeAligner:
    """Maps samples onto the fusion timeline and releases them in valid-time order.

    ``inputs``: link name -> :class:`SourceTiming`. Counts in :attr:`counters`.
    """

    def __init__(self, cfg, inputs: dict[str, SourceTiming]) -> None:
        self.cfg = cfg
        self.inputs = inputs
        self.domains: dict[str, ClockModel] = {}
        self.timesync: dict[str, TimesyncEstimator] = {}
        self.primary_source: str | None = cfg.primary_imu or None
        self._primary_locked = False
        self.primary_domain: str | None = None
        self.epoch_s = 0.0
        self.t_head_s: float | None = None      # newest primary IMU sample, fusion s
        self.t_core_s = -math.inf               # last released, fusion s
        self._t_primary_dev: float | None = None
        self._last_primary_dev: tuple[float, float] | None = None   # (device, rx) s, kept
        self._primary_restarts = 0              # its domain's restarts at the last IMU sample
        self._heap: list = []
        self._late: list = []                   # (fusion s, sample) behind the core, to release
        self._seq = 0
        self.predictor = OutputPredictor()
        self.counters = {"released": 0, "late_fused": 0, "late_dropped": 0, "no_timeline": 0,
                         "imu_secondary": 0, "imu_not_increasing": 0, "forced": 0,
                         "timeline_restarts": 0, "timesync_used": 0,
                         "timesync_inconsistent": 0}
        self._warned: set[str] = set()
        self._timesync_bad: dict[str, int] = {}     # link -> inconsistent replies in a row

    # --- clocks --------------------------------------------------------------------------
    def domain(self, name: str) -> ClockModel:
        """The clock model of domain ``name`` (created on first use)."""
        m = self.domains.get(name)
        if m is None:
            c = self.cfg
            m = self.domains[name] = ClockModel(name, tau_s=c.clock_fit_tau_s,
                                                rise_s_per_s=c.clock_envelope_rise_s_per_s,
                                                jump_s=c.clock_jump_s)
        return m

    @property
    def primary_clock(self) -> ClockModel | None:
        """The primary IMU's clock model, once the primary IMU was heard."""
        return self.domains.get(self.primary_domain) if self.primary_domain else None

    def fusion_to_mono(self, t_s: float) -> float:
        """Monotonic time of fusion time ``t_s``."""
        return self.primary_clock.to_mono(t_s - self.epoch_s)

    def mono_to_fusion(self, t_mono_s: float) -> float:
        """Fusion time of monotonic time ``t_mono_s``."""
        return self.primary_clock.to_device(t_mono_s) + self.epoch_s

    def _warn_once(self, key: str, msg: str, *args) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(msg, *args)

    # --- samples -------------------------------------------------------------------------
    def add(self, link: str, sample) -> str:
        """Map one decoded sample of ``link`` onto the timeline and queue it.

        Returns what happened: ``"primary"`` (the primary IMU: the timeline advanced),
        ``"queued"``, or the counter name of why it was not queued."""
        src = self.inputs[link]
        kind = KIND_OF[type(sample).__name__]
        dom = self.domain(src.domain)
        if kind == "imu":
            if self.primary_source is None and sample.valid:
                self.primary_source = sample.source
            if sample.source != self.primary_source:
                self.counters["imu_secondary"] += 1
                if not src.receive_timestamps:
                    dom.observe(sample.t_device_s, sample.t_rx_s)
                return "imu_secondary"
            if not self._primary_locked:
                self._primary_locked = True
                self.primary_domain = src.domain
                log.info("primary IMU: %s (clock domain %s); the fusion timeline is its "
                         "device time", sample.source, src.domain)
            return self._add_primary(src, dom, sample)
        if not src.receive_timestamps:
            dom.observe(sample.t_device_s, sample.t_rx_s)
        p = self.primary_clock
        if p is None or not p.ready:
            self.counters["no_timeline"] += 1
            return "no_timeline"
        if src.receive_timestamps:
            t = self.mono_to_fusion(sample.t_rx_s)
        elif src.domain == self.primary_domain:
            t = sample.t_device_s + self.epoch_s
        else:
            t = self.mono_to_fusion(dom.to_mono(sample.t_device_s))
        t -= src.latency_s[kind]
        if t < self.t_core_s:
            # an aiding sample behind the core keeps its own time: every measurement model
            # reads the INS history at it (3 s are kept). Beyond late_fuse_max_s of fusion
            # time, or late_drop_s monotonic, it is dropped
            late_mono_s = (self.t_core_s - t) * p.rate
            if late_mono_s > self.cfg.late_drop_s or self.t_core_s - t > self.cfg.late_fuse_max_s:
                self.counters["late_dropped"] += 1
                self._warn_once(f"late:{sample.source}", "%s: sample %.3f s (monotonic) behind "
                                "the fusion core: dropped (counted in late_dropped)",
                                sample.source, late_mono_s)
                return "late_dropped"
            self.counters["late_fused"] += 1
            self._late.append((t, sample))
            return "queued"
        self._push(t, sample)
        return "queued"

    def _add_primary(self, src: SourceTiming, dom: ClockModel, s: ImuSample) -> str:
        if src.receive_timestamps:
            t_dev = s.t_rx_s
            dom.observe(t_dev, t_dev)
        else:
            t_dev = s.t_device_s
            dom.observe(t_dev, s.t_rx_s)
            last, self._last_primary_dev = self._last_primary_dev, (t_dev, s.t_rx_s)
            # the clock restarted since the previous IMU sample (this one, or another message
            # of the same clock that arrived first, made the model restart); a gap in the
            # data, or a late burst after a stall, is no restart
            restarted = dom.restarts != self._primary_restarts
            self._primary_restarts = dom.restarts
            if restarted and self.t_head_s is not None:
                # the IMU's clock restarted: the timeline continues where it was
                # the step is the receive-time advance in device seconds: the sample's own
                # interval came from the jumped clock
                step = max(s.t_rx_s - last[1], 0.0) / dom.rate if last is not None else 0.0
                self.epoch_s = self.t_head_s + step - t_dev
                self._t_primary_dev = None
                self.counters["timeline_restarts"] += 1
                log.warning("primary IMU %s: device clock restarted; fusion timeline continued "
                            "at %.3f s", s.source, self.t_head_s)
        if self._t_primary_dev is not None and t_dev <= self._t_primary_dev:
            self.counters["imu_not_increasing"] += 1
            return "imu_not_increasing"
        self._t_primary_dev = t_dev
        t = t_dev + self.epoch_s - src.latency_s["imu"]
        if self.t_head_s is not None and t <= self.t_head_s:
            self.counters["imu_not_increasing"] += 1
            return "imu_not_increasing"
        self.t_head_s = t
        self.predictor.add(t, s)
        self._push(t, s)
        return "primary"

    def _push(self, t: float, sample) -> None:
        self._seq += 1
        heapq.heappush(self._heap, (t, self._seq, sample))

    def release(self, hold_aiding: bool = False) -> list[tuple[float, object]]:
        """Samples due for the fusion core, (fusion time, sample) in non-decreasing time,
        after the late ones (behind the core, at their own times: aiding only).

        ``hold_aiding``: an aiding sample at the head of the queue waits (and everything
        after it) unless it is overdue by ``aiding_defer_s``; the daemon releases aiding
        samples right after an output instant, so that their (costly) measurement updates
        run in the gap before the next output instead of delaying it."""
        heap = self._heap
        if not heap or self.t_head_s is None:
            return []
        rate = self.primary_clock.rate
        horizon = self.t_head_s - self.cfg.reorder_window_s / rate
        overdue = horizon - self.cfg.aiding_defer_s / rate
        out = []
        while heap and (heap[0][0] <= horizon or len(heap) > self.cfg.max_pending):
            t, _, sample = heap[0]
            if t > horizon:
                self.counters["forced"] += 1
            elif hold_aiding and t > overdue and not isinstance(sample, ImuSample):
                break
            heapq.heappop(heap)
            out.append((t, sample))
        if out:
            self.t_core_s = out[-1][0]
            self.counters["released"] += len(out)
            self.predictor.released(self.t_core_s)
        if self._late:
            # the late ones first: at their own (earlier) times, behind the core
            out = self._late + out
            self.counters["released"] += len(self._late)
            self._late = []
        return out

    @property
    def pending(self) -> int:
        """Samples waiting in the reorder window."""
        return len(self._heap)

    # --- TIMESYNC ------------------------------------------------------------------------
    def timesync_reply(self, link: str, s: TimeSync) -> None:
        """A TIMESYNC reply from the peer on ``link`` (``tc1_ns`` != 0)."""
        est = self.timesync.get(link)
        if est is None:
            est = self.timesync[link] = TimesyncEstimator(self.cfg.timesync_max_rtt_s)
        pair = est.reply(s)
        if pair is None:
            return
        dom = self.domain(self.inputs[link].domain)
        if not dom.ready:
            return
        t_peer, t_mono = pair
        residual = t_mono - dom.to_mono(t_peer)
        if abs(residual) <= self.cfg.timesync_tolerance_s:
            dom.observe_pair(t_peer, t_mono)
            self.counters["timesync_used"] += 1
            self._timesync_bad[link] = 0
            return
        self.counters["timesync_inconsistent"] += 1
        run = self._timesync_bad[link] = self._timesync_bad.get(link, 0) + 1
        # one reply off is a descheduled peer or a clock model still settling (ArduCopter
        # SITL: one of ~50 at its boot, 0.05-0.25 s): counted, said at info level; only a
        # clock that keeps differing is a fault worth a warning
        if run == 1 and f"timesync1:{link}" not in self._warned:
            self._warned.add(f"timesync1:{link}")
            log.info("%s: a TIMESYNC reply differs from the clock of its messages by %.3f s: "
                     "not used", link, residual)
        if run >= TIMESYNC_WARN_RUN:
            self._warn_once(f"timesync:{link}", "%s: TIMESYNC clock differs from the clock of "
                            "its messages by %.3f s (%d replies in a row): not used for their "
                            "alignment", link, residual, run)


class OutputPredictor:
    """Carries the fusion core's solution forward over the primary IMU samples that are
    still in the reorder window, to the newest one (an output predictor: the outputs add
    no latency). A short strapdown integration in NED (attitude, velocity with gravity,
    Coriolis and transport rate, position); over the window (tens of ms) its errors are
    far below the solution's. The integration runs compiled (:func:`_carry_forward`): an
    output instant carries the solution over all the pending samples (25 at 1 kHz)."""

    def __init__(self) -> None:
        # (t_s, row): row = (dtheta_b_rad[3], dv_b_mps[3], dt_s, omega_b_radps[3]), or None
        # for a rate sample without an interval (nothing to integrate)
        self._pending: deque = deque()
        self._last_t_s: float | None = None

    def add(self, t_s: float, s: ImuSample) -> None:
        """A primary IMU sample at fusion time ``t_s`` (queued for the core). Like the
        core, it integrates the time the timeline advanced since the previous sample when
        that differs from the sample's own interval (a gap, a lost predecessor, a device
        clock jump the timeline stepped over)."""
        prev, self._last_t_s = self._last_t_s, t_s
        if s.dtheta_b_rad is not None:
            dt = s.dt_s
            w = tuple(x / dt for x in s.dtheta_b_rad)
            dth, dv = s.dtheta_b_rad, s.dv_b_mps
        elif s.dt_s:
            dt = s.dt_s
            w, f = s.omega_b_radps, s.f_b_mps2
            dth, dv = (w[0] * dt, w[1] * dt, w[2] * dt), (f[0] * dt, f[1] * dt, f[2] * dt)
        else:
            self._pending.append((t_s, None))
            return
        if prev is not None and 0.0 < t_s - prev and abs(t_s - prev - dt) > 0.25 * dt:
            k = (t_s - prev) / dt
            dth, dv, dt = tuple(x * k for x in dth), tuple(x * k for x in dv), t_s - prev
        self._pending.append((t_s, (*dth, *dv, dt, *w)))

    def released(self, t_core_s: float) -> None:
        """Forget the samples the core has taken (time <= ``t_core_s``)."""
        p = self._pending
        while p and p[0][0] <= t_core_s:
            p.popleft()

    @property
    def pending(self) -> int:
        """IMU samples ahead of the core."""
        return len(self._pending)

    def predict(self, sol, bias=None):
        """``sol`` (a NavSolution at the core's time) carried to the newest pending IMU
        sample. ``bias``: optional (gyro_bias_radps, accel_bias_mps2) 3-tuples to compensate."""
        t_sol = sol.t_s
        items = [it for it in self._pending if it[0] > t_sol]
        if not items:
            return sol
        rows = [row for _, row in items if row is not None]
        nav = np.array((sol.lat_rad, sol.lon_rad, sol.h_m, *sol.v_n_mps, *sol.q_nb,
                        *sol.omega_b_radps))
        if rows:
            bg, ba = bias if bias is not None else ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
            _carry_forward(nav, np.array((*bg, *ba)), np.array(rows))
        lat, lon, h, vn, ve, vd, q0, q1, q2, q3, wx, wy, wz = nav.tolist()
        norm = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        q0, q1, q2, q3 = q = (q0 / norm, q1 / norm, q2 / norm, q3 / norm)
        euler = (math.atan2(2.0 * (q2 * q3 + q0 * q1), 1.0 - 2.0 * (q1 * q1 + q2 * q2)),
                 -math.asin(max(-1.0, min(1.0, 2.0 * (q1 * q3 - q0 * q2)))),
                 math.atan2(2.0 * (q1 * q2 + q0 * q3), 1.0 - 2.0 * (q2 * q2 + q3 * q3)))
        return replace(sol, t_s=items[-1][0], lat_rad=lat, lon_rad=lon, h_m=h,
                       v_n_mps=(vn, ve, vd), q_nb=q, euler_rad=euler, omega_b_radps=(wx, wy, wz))


@njit(cache=True, error_model="numpy")
def _carry_forward(nav, bias, rows):
    """The predictor's strapdown integration, in place on nav = (lat_rad, lon_rad, h_m
    geodetic; v_n_mps[3] NED m/s; q_nb[4] body FRD -> NED, scalar first; omega_b_radps[3]
    body rad/s) over the IMU ``rows`` (dtheta_b_rad[3] and dv_b_mps[3] body-frame
    increments, dt_s, omega_b_radps[3]) compensated with ``bias`` (gyro rad/s[3], accel
    m/s^2[3], body frame): attitude by the body and navigation-frame (Earth + transport)
    rotations, velocity by the specific force in NED plus gravity, Coriolis and transport
    rate, position trapezoidal; radii, gravity and Earth rate at the starting position.
    omega_b_radps ends as the last compensated rate; q_nb is left unnormalized."""
    lat, lon, h = nav[0], nav[1], nav[2]
    vn, ve, vd = nav[3], nav[4], nav[5]
    q0, q1, q2, q3 = nav[6], nav[7], nav[8], nav[9]
    r_n, r_e = radii_scalar_m(lat)
    g = gravity_scalar_mps2(lat, h)
    sin_l, cos_l = math.sin(lat), math.cos(lat)
    w_ie_n, w_ie_d = OMEGA_IE_RADPS * cos_l, -OMEGA_IE_RADPS * sin_l
    for k in range(rows.shape[0]):
        dt = rows[k, 6]
        ax, ay, az = (rows[k, 0] - bias[0] * dt, rows[k, 1] - bias[1] * dt,
                      rows[k, 2] - bias[2] * dt)
        ux, uy, uz = (rows[k, 3] - bias[3] * dt, rows[k, 4] - bias[4] * dt,
                      rows[k, 5] - bias[5] * dt)
        for i in range(3):
            nav[10 + i] = rows[k, 7 + i] - bias[i]
        # navigation-frame rate (Earth + transport), applied as a left rotation
        rn, re = r_n + h, r_e + h
        w_en_n, w_en_e, w_en_d = ve / re, -vn / rn, -ve * sin_l / (cos_l * re)
        nx, ny, nz = -(w_ie_n + w_en_n) * dt, -w_en_e * dt, -(w_ie_d + w_en_d) * dt
        b0, b1, b2, b3 = rotvec_quat4(ax, ay, az)
        m0, m1, m2, m3 = quat_mul4(q0, q1, q2, q3, b0, b1, b2, b3)
        a0, a1, a2, a3 = rotvec_quat4(nx, ny, nz)
        q0, q1, q2, q3 = quat_mul4(a0, a1, a2, a3, m0, m1, m2, m3)
        # specific force to NED, gravity, Coriolis and transport
        fx, fy, fz = rotate4(q0, q1, q2, q3, ux, uy, uz)
        cx, cy, cz = 2.0 * w_ie_n + w_en_n, w_en_e, 2.0 * w_ie_d + w_en_d
        cor_n, cor_e, cor_d = cy * vd - cz * ve, cz * vn - cx * vd, cx * ve - cy * vn
        vn1 = vn + fx - cor_n * dt
        ve1 = ve + fy - cor_e * dt
        vd1 = vd + fz + (g - cor_d) * dt
        lat += 0.5 * (vn + vn1) * dt / rn
        lon += 0.5 * (ve + ve1) * dt / (re * cos_l)
        h -= 0.5 * (vd + vd1) * dt
        vn, ve, vd = vn1, ve1, vd1
    nav[0], nav[1], nav[2] = lat, lon, h
    nav[3], nav[4], nav[5] = vn, ve, vd
    nav[6], nav[7], nav[8], nav[9] = q0, q1, q2, q3
