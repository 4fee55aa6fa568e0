"""The daemon's composition root: wires the configured objects and runs them in an asyncio
``TaskGroup``.

Two layers:

- :class:`NavPipeline` -- the one synchronous path from received bytes to output frames:
  codec (bytes -> samples) -> :class:`~kns_service.timing.TimeAligner` (device clocks ->
  fusion timeline, reorder window) -> :class:`~kns_service.fusion.FusionCore` -> output
  predictor -> :class:`~kns_service.mavlink_out.MavlinkOutput`. Its decisions depend only
  on the chunks handed in (link, bytes, receive time) and their order, so ``kns replay``
  (:mod:`kns_service.replay`) runs the very same object on a recording and reproduces the
  live solutions bit for bit.
- :class:`App` -- the asyncio shell: transports (UDP datagrams stamped with the kernel's
  receive time), one reader task per input (the fusion loop: each chunk is recorded, then
  processed inline), HEARTBEAT and TIMESYNC timers, the autopilot link
  (:class:`~kns_service.autopilot.AutopilotLink`: stream requests, rate checks, reboots,
  origin; fed by the flight-controller link's messages, polled every 0.1 s and right after
  each COMMAND_ACK), the health task (systemd STATUS and
  watchdog, health log, source loss, recorder flush), a warm-up of the fusion core before
  READY, and a clean shutdown on request (SIGTERM/SIGINT in ``kns run``).

Within a chunk the outputs due are built first (core solution + output predictor over the
reorder window), then the due samples enter the core, aiding samples preferably right
after an output instant: the costly measurement updates never sit between an IMU arrival
and the ODOMETRY it causes.

Nothing happens at import.
"""
from __future__ import annotations

import asyncio
import gc
import json
import logging
import math
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.codecs.kns_frames import KnsFrameCodec
from drivers.codecs.mavlink import MavlinkCodec, MavlinkConfig, RawImuScale
from drivers.codecs.nmea import NmeaCodec, NmeaConfig
from drivers.codecs.ubx import UbxCodec
from drivers.samples import TimeSync
from drivers.transports import UdpTransport, transport_for_url
from drivers.counters import Reason
from drivers.validation import Limits, StuckDetector

from .autopilot import AutopilotLink, daemon_plan, describe
from .calibration_store import CalibrationStore
from .config import KINDS, DaemonConfig, InputConfig
from .nav import calibration as nav_calibration
from .nav.earth import G0_MPS2
from .fusion import FusionCore, aged
from .health import HealthMonitor, SdNotify, format_rates, format_rejections
from .mavlink_out import MavlinkOutput, sigma_h_v
from .recorder import INPUT_LAG_MS_MAX, input_flags
from .timing import KIND_OF, OutputPredictor, SourceTiming, TimeAligner

log = logging.getLogger(__name__)

AUTOPILOT_POLL_S = 0.1
HEALTH_TICK_MAX_S = 0.25         # the health task wakes at least this often (monotonic s)
# a UDP receive buffer below this (bytes, as the kernel accounts it: ~0.9 KB per small
# datagram) cannot hold a 2 s stall of a 1 kHz IMU
MIN_RCVBUF_BYTES = 3 << 20
BEHIND_WARN_S = 1.0              # the fusion loop this far behind its inputs is said (s)
CAUGHT_UP_S = 0.1                # ... and caught up again once back within this (s)
FUSION_SLICE_S = 0.02            # the fusion loop yields to the event loop after this much
                                 # work (s), so that the sockets keep being drained
# warm-up without a configured alignment position: (lat rad, lon rad, h m)
WARMUP_POSITION = (0.8, 0.7, 100.0)
WARMUP_STATIC_S = 1.0            # the warm-up's levelling window (s)
WARMUP_EXTRA_S = 3.0             # warm-up runs this long past the static alignment (s)
# sources whose silence is not a navigation source lost: TIMESYNC (ArduPilot's is not
# periodic: it only answers ours), the autopilot's attitude (used to align, not fused)
NOT_NAVIGATION_SOURCES = ("/TIMESYNC", "/ATTITUDE")
NOTICE_LOG_LEVEL = {"error": logging.ERROR, "critical": logging.CRITICAL,
                    "warning": logging.WARNING}


def make_codec(inp: InputConfig):
    """The codec of one input, its sample sources prefixed with the input's name."""
    limits = Limits(min_fix_type=inp.min_fix_type)
    if inp.protocol == "mavlink":
        m = inp.mavlink
        mcfg = MavlinkConfig(
            allowed_systems=frozenset(m.allowed_systems) or None,
            allowed_components=frozenset(m.allowed_components) or None,
            signing_key=m.signing_key(),
            require_signing=m.require_signing,
            raw_imu_scale=RawImuScale(m.raw_imu_accel_mps2_per_lsb, m.raw_imu_gyro_radps_per_lsb),
            geoid_undulation_m=m.geoid_undulation_m,
            datagrams=inp.url.startswith("udp"))
        return MavlinkCodec(inp.name, config=mcfg, limits=limits)
    if inp.protocol == "kns-frames":
        return KnsFrameCodec(inp.name, limits=limits)
    if inp.protocol == "ubx":
        return UbxCodec(inp.name, limits=limits)
    return NmeaCodec(inp.name, config=NmeaConfig(frozenset(inp.nmea_sentences)), limits=limits)


MAVLINK_SIGNING_EPOCH_UNIX_S = 1_420_070_400          # 2015-01-01T00:00:00Z


def sign_outputs(mav, inp: InputConfig, now_unix_s: float) -> bool:
    """Sign the frames ``mav`` packs with the signing key of link ``inp`` (if it has one):
    link id 0, the timestamp started at the MAVLink epoch clock (10 us units since
    2015-01-01) so that receivers' replay protection accepts it."""
    key = inp.mavlink.signing_key() if inp.protocol == "mavlink" else None
    if key is None:
        return False
    mav.signing.secret_key = key
    mav.signing.link_id = 0
    mav.signing.timestamp = int((now_unix_s - MAVLINK_SIGNING_EPOCH_UNIX_S) * 1e5)
    mav.signing.sign_outgoing = True
    return True


@dataclass
class Link:
    """One input at run time: its config, codec, fused kinds, the chunks processed and the
    receive time of the last (monotonic s)."""

    cfg: InputConfig
    codec: object
    kinds: frozenset[str]
    processed_chunks: int = 0
    last_processed_s: float = -math.inf


Send = Callable[[str, bytes, float], None]


class NavPipeline:
    """Received chunks -> samples -> timeline -> FusionCore -> output frames.

    ``send(link, frame, t_s)`` takes every output frame; ``on_solution(t_s, sol)`` every
    solution behind an output instant (the predicted one the outputs are built from);
    ``on_event(t_s, kind, text)`` mode changes and faults; ``on_admitted(link, sender)``
    a chunk of ``link`` from ``sender`` with a valid frame of its device; ``prior`` a stored calibration
    for a warm start (kns_service.calibration_store). ``clock`` (monotonic s) is read
    only to measure the latency of the outputs and to stamp TIMESYNC answers; without it
    (replay) the receive time stands in. ``wall_clock`` dates GPS_INPUT only.
    """

    def __init__(self, cfg: DaemonConfig, *, send: Send | None = None,
                 on_solution: Callable | None = None, on_event: Callable | None = None,
                 on_admitted: Callable | None = None, clock: Callable[[], float] | None = None,
                 wall_clock: Callable[[], float] = time.time, prior: dict | None = None) -> None:
        self.cfg = cfg
        self.links = {i.name: Link(i, make_codec(i), frozenset(i.fused_kinds)) for i in cfg.inputs}
        timing = {i.name: SourceTiming(i.clock_domain, i.timestamps == "receive",
                                       {k: i.latency_s.of(k) for k in KINDS})
                  for i in cfg.inputs}
        self.aligner = TimeAligner(cfg.timing, timing)
        self.core = FusionCore(cfg.fusion, prior=prior)
        self.output = MavlinkOutput(cfg.output, wall_clock=wall_clock)
        self.output_link = cfg.output_link
        if self.output_link and not cfg.output.mavlink1:
            sign_outputs(self.output.mav, cfg.input(self.output_link), wall_clock())
        self._send = send or (lambda link, frame, t_s: None)
        self._on_solution = on_solution or (lambda t_s, sol: None)
        self._on_event = on_event or (lambda t_s, kind, text: None)
        self._on_admitted = on_admitted or (lambda link, sender: None)
        self._clock = clock
        self._n_transitions = 0
        self.latencies_s: deque[float] = deque(maxlen=200_000)
        self.counters = {"chunks": 0, "stale_chunks": 0, "samples": 0, "kind_filtered": 0,
                         "output_instants": 0, "timesync_answered": 0, "timesync_replies": 0}
        self._n_restarts = 0
        self._outputs_owed = False
        self.last_solution = None
        self.stuck = StuckDetector()

    # --- the fusion loop ------------------------------------------------------------------
    def on_chunk(self, link: str, data: bytes, t_rx_s: float, *, lag_ms: int = 0,
                 outputs: bool = True, sender=None) -> None:
        """Process one chunk received on ``link`` at ``t_rx_s`` (monotonic s) from
        ``sender``, ``lag_ms`` after its arrival; ``outputs`` False: a chunk of a backlog
        being caught up, whose outputs would be stale (none are built). When it holds a
        valid frame from the link's own device, ``on_admitted(link, sender)`` is called
        before anything is answered."""
        L = self.links[link]
        L.processed_chunks += 1
        L.last_processed_s = t_rx_s
        self.counters["chunks"] += 1
        if not outputs:
            self.counters["stale_chunks"] += 1
        primary = False
        aligner = self.aligner
        admitted = L.codec.frames_admitted
        samples = L.codec.feed(data, t_rx_s)
        if L.codec.frames_admitted > admitted:
            self._on_admitted(link, sender)
        for s in samples:
            self.counters["samples"] += 1
            if isinstance(s, TimeSync):
                self._timesync(link, s)
                continue
            if KIND_OF[type(s).__name__] not in L.kinds:
                self.counters["kind_filtered"] += 1
                continue
            if self.stuck.stuck(s):
                L.codec.counters.reject(s.source, Reason.STUCK)
                continue
            if aligner.add(link, s) == "primary":
                primary = True
        emitted = False
        # a backlog's last chunk may be an aiding one: it builds the outputs its stale
        # predecessors owed
        self._outputs_owed |= primary and not outputs
        if outputs and (primary or self._outputs_owed):
            self._outputs_owed = False
            # outputs first, from the core as it is and the predictor over everything still
            # in the window (the new IMU sample included): the measurement updates that
            # the release below may trigger add nothing to this output's latency, and
            # aiding samples are released right after an output instant, so that their
            # updates are done before the next one is due
            emitted = self._outputs(t_rx_s, lag_ms * 1e-3)
        released = aligner.release(
            hold_aiding=outputs and self.last_solution is not None and not emitted)
        self._clock_restarts(t_rx_s)
        if released:
            push = self.core.push
            for t_s, s in released:
                push(s, t_s)
            if self.core.notices:
                self._notices(t_rx_s)
            if len(self.core.modes.transitions) != self._n_transitions:
                self._mode_changes(t_rx_s)

    def _notices(self, t_rx_s: float) -> None:
        """What the core found (divergence, suspect GNSS, inconsistency): logged, recorded
        and sent as STATUSTEXT."""
        for t_s, severity, text in self.core.notices:
            log.log(NOTICE_LOG_LEVEL.get(severity, logging.INFO), "at t=%.2f s: %s", t_s, text)
            self._on_event(t_rx_s, "integrity", f"KNS: {text}")
            self.statustext(f"KNS: {text}", severity, t_rx_s)
        self.core.notices.clear()

    def _clock_restarts(self, t_rx_s: float) -> None:
        """A clock model restarted: the filter's covariance grows by the timing
        uncertainty (``timing.restart_sigma_s``), and it is said."""
        n = sum(m.restarts for m in self.aligner.domains.values())
        if n == self._n_restarts:
            return
        self._n_restarts = n
        self.core.time_uncertain(self.cfg.timing.restart_sigma_s)
        text = "KNS: a device clock restarted; timing uncertain, covariance grown"
        self._on_event(t_rx_s, "clock", text)
        self.statustext(text, "warning", t_rx_s)

    def _outputs(self, t_rx_s: float, lag_s: float) -> bool:
        """Build and send the streams due at ``t_rx_s``, from data that arrived ``lag_s``
        (monotonic s) ago; whether it was an output instant."""
        names = self.output.due(t_rx_s)
        if not names:
            return False
        sol = self.core.solution()
        if sol is None:
            return False
        sol = self.aligner.predictor.predict(sol, self._bias())
        # its age: from when its newest IMU sample was valid (the clock model's time of it:
        # a link that stalled and delivered in a burst made it older than its arrival) to
        # now, in the solution's own time (fusion s: device clocks may run K times faster)
        # beyond the delay a consumer compensates anyway (output.age_tolerance_s, monotonic)
        age_mono = t_rx_s + lag_s - self.aligner.fusion_to_mono(sol.t_s)
        excess_mono = age_mono - self.cfg.output.age_tolerance_s
        sol = aged(sol, max(excess_mono, 0.0) / self.aligner.primary_clock.rate,
                   self.cfg.output.age_accel_sigma_mps2)
        self.last_solution = sol
        self.counters["output_instants"] += 1
        now = self._clock() if self._clock is not None else t_rx_s
        self._on_solution(now, sol)
        frames = self.output.frames(sol, names, self.time_usec(sol.t_s))
        for f in frames:
            self._send(self.output_link, f, now)
        if frames and self._clock is not None and "ODOMETRY" in names:
            self.latencies_s.append(self._clock() - t_rx_s)
        return True

    def _bias(self):
        """(gyro bias rad/s, accel bias m/s^2) estimated by the filter, for the predictor."""
        est = getattr(self.core.filter, "est", None)
        if est is None:
            return None
        return tuple(map(float, est.gyro_bias_radps[0])), tuple(map(float, est.accel_bias_mps2[0]))

    def time_usec(self, t_s: float) -> int:
        """Output timestamp (us) of fusion time ``t_s`` in the configured time base."""
        if self.cfg.output.time_base == "fusion":
            return max(0, int(round(t_s * 1e6)))
        return max(0, int(round(self.aligner.fusion_to_mono(t_s) * 1e6)))

    def now_in_time_base_ns(self, t_mono_s: float) -> int:
        """Our clock (ns) in the configured time base, for TIMESYNC answers."""
        if self.cfg.output.time_base == "fusion" and self.aligner.primary_clock is not None:
            return max(1, int(round(self.aligner.mono_to_fusion(t_mono_s) * 1e9)))
        return max(1, int(round(t_mono_s * 1e9)))

    def _timesync(self, link: str, s: TimeSync) -> None:
        if s.tc1_ns == 0:                       # the peer asks: answer with our clock
            now = self._clock() if self._clock is not None else s.t_rx_s
            frame = self.output.timesync(self.now_in_time_base_ns(now), s.ts1_ns)
            self._send(link, frame, now)
            self.counters["timesync_answered"] += 1
        else:
            self.counters["timesync_replies"] += 1
            self.aligner.timesync_reply(link, s)

    def _mode_changes(self, t_rx_s: float) -> None:
        trs = self.core.modes.transitions
        sol = self.core.solution()
        while self._n_transitions < len(trs):
            tr = trs[self._n_transitions]
            self._n_transitions += 1
            sig_h = sigma_h_v(sol)[0] if sol is not None else math.nan
            degraded = tr.new == "inertial" and tr.old in ("gnss", "rvs") or (
                tr.old == "gnss" and tr.new == "rvs")
            log.log(logging.WARNING if degraded else logging.INFO,
                    "mode %s -> %s at t=%.2f s: %s (quality %s, sigma_h %.1f m, sources %s)",
                    tr.old, tr.new, float(tr.t_s), tr.reason,
                    sol.quality if sol is not None else "-", sig_h,
                    ", ".join(sorted(self.codec_counts())))
            text = f"KNS {tr.old}->{tr.new}: {tr.reason}"
            self._on_event(t_rx_s, "mode", text)
            self.statustext(text, "warning" if degraded else "info", t_rx_s)

    def statustext(self, text: str, severity: str, t_s: float) -> None:
        """Send a STATUSTEXT (if enabled) on the output link."""
        if self.cfg.output.statustext and self.output_link:
            for f in self.output.statustext(text, severity):
                self._send(self.output_link, f, t_s)

    # --- reports -------------------------------------------------------------------------
    def codec_counts(self) -> dict[str, dict[str, int]]:
        """Merged ``{source: {accepted/reason: n}}`` of every codec."""
        out: dict[str, dict[str, int]] = {}
        for L in self.links.values():
            out.update(L.codec.counters.as_dict())
        return out

    def gate_counts(self) -> dict[str, int]:
        """The filter's measurement updates and innovation-gate rejections, per measurement."""
        f = self.core.filter
        return {} if f is None else {k: int(v[0]) for k, v in f.counters.items()}

    def latency_summary(self) -> dict[str, float]:
        """Median, p99 and max of IMU arrival -> ODOMETRY built and sent, ms."""
        if not self.latencies_s:
            return {"n": 0}
        a = np.asarray(self.latencies_s) * 1e3
        return {"n": int(a.size), "median_ms": float(np.median(a)),
                "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}

    def status_line(self) -> str:
        """One line: mode, validity, quality, sigma, the sources."""
        sol = self.core.solution()
        if sol is None:
            return f"mode=align (waiting for alignment) pending={self.aligner.pending}"
        sig_h, sig_v = sigma_h_v(sol)
        return (f"mode={sol.mode} {'valid' if sol.valid else 'INVALID'} quality={sol.quality} "
                f"sigma_h={sig_h:.1f}m sigma_v={sig_v:.1f}m t={float(sol.t_s):.1f}s "
                f"resets={sol.reset_counter}")

    def stats(self) -> dict:
        """Counters of every stage (for the stats file and the benchmark)."""
        return {"pipeline": dict(self.counters), "codecs": self.codec_counts(),
                "aligner": dict(self.aligner.counters),
                "clocks": {n: m.summary() for n, m in self.aligner.domains.items()},
                "timesync": {n: vars(e) for n, e in self.aligner.timesync.items()},
                "core": {k: int(v) for k, v in self.core.counters.items()},
                "gate": self.gate_counts(),
                "warm_started": list(self.core.warm_started),
                "modes": [(float(t.t_s), t.old, t.new, t.reason)
                          for t in self.core.modes.transitions],
                "outputs": {"sent": dict(self.output.counters.sent),
                            "suppressed_invalid": self.output.counters.suppressed_invalid,
                            "quiet_episodes": self.output.counters.quiet_episodes},
                "latency": self.latency_summary(),
                "primary_imu": self.aligner.primary_source}


class _Stop(Exception):
    """Raised inside the task group to end it."""


class _WarmUpInterrupted(BaseException):
    """SIGINT/SIGTERM arrived during the warm-up (raised by its signal handler)."""


class StartupError(RuntimeError):
    """An input could not be opened (the message names it and why)."""


@dataclass
class _Periodic:
    period_s: float
    next_s: float = 0.0

    def due(self, now_s: float) -> bool:
        if self.period_s <= 0 or now_s < self.next_s:
            return False
        self.next_s = now_s + self.period_s
        return True


@dataclass
class App:
    """The daemon: ``await App(cfg).run()`` until :meth:`request_stop`.

    ``clock`` is the monotonic clock stamping every received chunk; ``env`` the environment
    (NOTIFY_SOCKET, WATCHDOG_USEC); ``stats_path`` receives a JSON of every counter at exit.
    """

    cfg: DaemonConfig
    clock: Callable[[], float] = time.monotonic
    wall_clock: Callable[[], float] = time.time
    env: dict | None = None
    stats_path: Path | None = None
    pipeline: NavPipeline = field(init=False)

    def __post_init__(self) -> None:
        self.recorder = None
        if self.cfg.recorder.enabled:
            from .recorder import Recorder
            self.recorder = Recorder(self.cfg.recorder, [i.name for i in self.cfg.inputs],
                                     config_text=self.cfg.toml_text,
                                     config_source=self.cfg.source, wall_clock=self.wall_clock,
                                     version=_version())
        self.calibration = None
        prior = None
        if self.cfg.calibration.path:
            self.calibration = CalibrationStore(self.cfg, self.wall_clock)
            prior = self.calibration.load()
        self.pipeline = NavPipeline(self.cfg, send=self._send, on_solution=self._on_solution,
                                    on_event=self._on_event, on_admitted=self._accept_peer,
                                    clock=self.clock, wall_clock=self.wall_clock, prior=prior)
        self._autopilot_wake = asyncio.Event()
        self.autopilot = self._autopilot_link()
        self.transports = {}
        self._data = asyncio.Event()
        for i in self.cfg.inputs:
            # the kernel's stamps are on CLOCK_REALTIME: usable with the real monotonic clock
            tr = transport_for_url(i.url, clock=self.clock, peer=i.peer,
                                   kernel_stamps=self.cfg.timing.kernel_rx_timestamps
                                   and self.clock is time.monotonic)
            tr.on_data = self._data.set
            self.transports[i.name] = tr
        self.notify = SdNotify(self.env)
        self.loss = HealthMonitor(self.cfg.health.source_timeout_s)
        self.health_log = HealthMonitor(self.cfg.health.source_timeout_s)
        self.health_status = HealthMonitor(self.cfg.health.source_timeout_s)
        self.ready = asyncio.Event()
        self._stop: asyncio.Event | None = None
        self._stop_reason = ""
        self._stalled = False
        self._progress_s = self.clock()      # monotonic s of the last chunk processed
        self._lag_s = 0.0                    # how late it was processed, s
        self._behind = False

    def _autopilot_link(self) -> AutopilotLink | None:
        """The autopilot link on the output link, observing that link's messages."""
        cfg = self.cfg
        if not cfg.output_link:
            return None
        ap = cfg.autopilot
        link = AutopilotLink(ap, daemon_plan(cfg), self.pipeline.output,
                             origin_wanted=ap.origin_wanted(cfg.output.gps_input_rate_hz),
                             geoid_undulation_m=cfg.output.geoid_undulation_m,
                             on_notice=self._autopilot_notice)
        self.pipeline.links[cfg.output_link].codec.observer = self._on_fc_message
        self.pipeline.output.origin_hold = link.origin_pending(self.clock())
        return link

    def _on_fc_message(self, msg, t_rx_s: float) -> None:
        try:
            self.autopilot.on_message(msg, t_rx_s)
            if msg.get_type() == "COMMAND_ACK":
                self._autopilot_wake.set()           # the next command need not wait
        except Exception as exc:                       # a malformed message: counted, never fatal
            self.autopilot.counters.bad_messages += 1
            log.debug("autopilot link: %s %s: %s", msg.get_type(), type(exc).__name__, exc)

    def _autopilot_notice(self, severity: str, text: str) -> None:
        now = self.clock()
        log.log(NOTICE_LOG_LEVEL.get(severity, logging.INFO), "%s", text)
        self.pipeline.statustext(text, severity, now)
        self._on_event(now, "autopilot", text)

    # --- sinks ---------------------------------------------------------------------------
    def _send(self, link: str | None, frame: bytes, t_s: float) -> None:
        tr = self.transports.get(link) if link else None
        if tr is not None:
            tr.send(frame)
        if self.recorder is not None:
            self.recorder.output(link or "", t_s, frame)

    def _on_solution(self, t_s: float, sol) -> None:
        if self.recorder is not None:
            self.recorder.solution(t_s, sol)

    def _on_event(self, t_s: float, kind: str, text: str) -> None:
        if self.recorder is not None:
            self.recorder.event(t_s, kind, text)

    # --- lifecycle -----------------------------------------------------------------------
    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask the daemon to shut down cleanly (safe from a signal handler)."""
        self._stop_reason = reason
        if self._stop is not None:
            self._stop.set()

    def local_address(self, link: str):
        """Bound (host, port) of a listening UDP input (e.g. for ephemeral ports)."""
        return self.transports[link].local_address

    async def run(self) -> None:
        """Open everything, run until stopped, then shut down cleanly."""
        self._stop = self._stop or asyncio.Event()
        if self._stop_reason:
            self._stop.set()
        if self.recorder is not None:
            self.recorder.open()
            self.recorder.event(self.clock(), "start", f"kns {_version()} started")
        try:
            for name, tr in self.transports.items():
                try:
                    await tr.open()
                except OSError as exc:
                    raise StartupError(f"input {name}: cannot open {tr.url}: {exc}") from exc
                buf = (f", receive buffer {tr.rcvbuf_bytes >> 10} KiB"
                       if isinstance(tr, UdpTransport) else "")
                log.info("input %s: %s (%s, kinds %s%s)", name, tr.url,
                         self.cfg.input(name).protocol,
                         ", ".join(self.cfg.input(name).fused_kinds), buf)
                if isinstance(tr, UdpTransport) and tr.rcvbuf_bytes < MIN_RCVBUF_BYTES:
                    log.warning("input %s: receive buffer only %d KiB (net.core.rmem_max): a "
                                "stall of the daemon may lose datagrams (counted); raise "
                                "net.core.rmem_max or grant CAP_NET_ADMIN (systemd/README.md)",
                                name, tr.rcvbuf_bytes >> 10)
            log.info("outputs on %s as system %d component %d: ODOMETRY %g Hz (%s/BODY_FRD, %s), "
                     "GLOBAL_POSITION_INT %g Hz, GPS_INPUT %g Hz, ESTIMATOR_STATUS %g Hz",
                     self.cfg.output_link or "(no link)", self.cfg.output.system_id,
                     self.cfg.output.component_id, self.cfg.output.odometry_rate_hz,
                     self.cfg.output.odometry_frame, self.cfg.output.estimator_type,
                     self.cfg.output.global_position_rate_hz, self.cfg.output.gps_input_rate_hz,
                     self.cfg.output.estimator_status_rate_hz)
            if self.autopilot is not None:
                log.info("%s", describe(self.cfg))
            self._interruptible(self._warm_up)
            # everything loaded so far (modules, dialects, the core) is never garbage: keep
            # it out of the collector's full passes, which would otherwise stall the loop
            gc.collect()
            gc.freeze()
            self.notify.ready(self.pipeline.status_line())
            self.ready.set()
            try:
                async with asyncio.TaskGroup() as tg:
                    tg.create_task(self._fusion_loop(), name="fusion")
                    if self.cfg.output_link:
                        tg.create_task(self._heartbeat_loop(), name="heartbeat")
                        if self.cfg.timing.timesync:
                            tg.create_task(self._timesync_loop(), name="timesync")
                        tg.create_task(self._autopilot_loop(), name="autopilot")
                    tg.create_task(self._health_loop(), name="health")
                    tg.create_task(self._stopper(), name="stopper")
            except* _Stop:
                pass
        finally:
            await self._shutdown()

    def _interruptible(self, work: Callable[[], None]) -> None:
        """Run ``work`` (synchronous: the event loop, and with it its signal handlers, wait)
        so that SIGINT or SIGTERM stops it at once and asks the daemon to stop."""
        if threading.current_thread() is not threading.main_thread():
            work()
            return

        def on_signal(signum, _frame):
            self.request_stop(f"received {signal.Signals(signum).name}")
            raise _WarmUpInterrupted
        old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            work()
        except _WarmUpInterrupted:
            log.info("warm-up interrupted: %s", self._stop_reason)
        finally:
            for sig, handler in old.items():
                signal.signal(sig, handler)

    def _warm_up(self) -> None:
        """Run a throwaway fusion core through a synthetic stationary alignment and a few
        GNSS fixes, carry its solution over one IMU sample with an output predictor and
        build each output once, so that the first real alignment and output instant do
        not stall the fusion loop for the one-off compilation and lazy loading (0.5 s on an
        idle 2-core machine with numba's cache warm; seconds when loaded or cold)."""
        from dataclasses import replace as _replace

        from drivers.samples import GnssFix, ImuSample
        t0 = time.perf_counter()
        try:
            fc = self.cfg.fusion
            # a short levelling window: what is to be compiled and loaded is the same
            fc = _replace(fc, alignment=_replace(fc.alignment, static_s=WARMUP_STATIC_S))
            core = FusionCore(fc)
            dt = 1.0 / fc.imu_rate_hz
            pos = fc.alignment.position
            lat, lon, h = ((math.radians(pos[0]), math.radians(pos[1]), pos[2]) if pos
                           else WARMUP_POSITION)
            fix = GnssFix(t_device_s=0.0, t_rx_s=0.0, source="warmup/gnss", lat_rad=lat,
                          lon_rad=lon, h_m=h, v_ned_mps=(0.0, 0.0, 0.0), sigma_h_m=1.0,
                          sigma_v_m=2.0, sigma_vel_mps=0.1, fix_type=3, ready=True, t_valid_s=0.0)
            core.push(fix, 0.0)
            n = int((fc.alignment.static_s + WARMUP_EXTRA_S) / dt)
            for k in range(1, n + 1):
                t = k * dt
                imu = ImuSample(t_device_s=t, t_rx_s=t, source="warmup/imu",
                                dtheta_b_rad=(0.0, 0.0, 0.0), dv_b_mps=(0.0, 0.0, -G0_MPS2 * dt),
                                dt_s=dt)
                core.push(imu, t)
                if k % int(1.0 / dt) == 0:
                    core.push(_replace(fix, t_device_s=t, t_valid_s=t), t)
            sol = core.solution()
            if sol is not None:
                predictor = OutputPredictor()
                predictor.add(sol.t_s + dt, imu)
                sol = predictor.predict(sol)
                out = MavlinkOutput(self.cfg.output, wall_clock=self.wall_clock)
                out.frames(sol, out.stream_names, 0)
            log.info("warm-up: fusion core aligned and outputs built in %.2f s (mode %s)",
                     time.perf_counter() - t0, sol.mode if sol is not None else "align")
        except Exception as exc:                       # never let the warm-up block a start
            log.warning("warm-up failed (%s: %s); continuing", type(exc).__name__, exc)

    async def _stopper(self) -> None:
        await self._stop.wait()
        log.info("shutting down: %s", self._stop_reason or "stop requested")
        raise _Stop

    def save_calibration(self, why: str) -> bool:
        """Save the calibration learnt so far, once the filter has had GNSS (else what it
        holds is only the configured prior)."""
        core = self.pipeline.core
        if self.calibration is None or core.filter is None or core.gnss is None \
                or not bool(core.gnss.acquired[0]):
            return False
        ok = self.calibration.save(nav_calibration.extract(core.filter), core.filter.t_s,
                                   core.modes.mode)
        if ok:
            log.log(logging.INFO if why == "shutdown" else logging.DEBUG,
                    "calibration saved (%s) to %s", why, self.calibration.path)
        return ok

    async def _shutdown(self) -> None:
        self.notify.stopping()
        self.save_calibration("shutdown")
        for tr in self.transports.values():
            try:
                await tr.close()
            except OSError as exc:
                log.warning("closing %s: %s", tr.url, exc)
        stats = self.stats()
        log.info("final: %s; latency %s; outputs %s", self.pipeline.status_line(),
                 stats["latency"], stats["outputs"]["sent"])
        if self.autopilot is not None:
            log.info("final: autopilot %s", self.autopilot.summary())
        if self.recorder is not None:
            self.recorder.event(self.clock(), "stop", "clean shutdown")
            self.recorder.close()
            log.info("recorder flushed and closed: %s", ", ".join(map(str, self.recorder.paths)))
        if self.stats_path is not None:
            Path(self.stats_path).write_text(json.dumps(stats, indent=1, default=str))
        self.notify.close()

    def stats(self) -> dict:
        """Every counter: the pipeline's, the transports', the recorder's, sd_notify's."""
        s = self.pipeline.stats()
        s["transports"] = {n: tr.stats.as_dict() for n, tr in self.transports.items()}
        s["recorder"] = None if self.recorder is None else {
            "paths": [str(p) for p in self.recorder.paths], "records": self.recorder.records,
            "write_errors": self.recorder.write_errors}
        s["sd_notify"] = {"sent": self.notify.sent, "errors": self.notify.errors}
        c = self.calibration
        s["calibration"] = None if c is None else {
            "path": str(c.path), "loaded": c.loaded is not None, "rejected": c.rejected,
            "saves": c.saves, "save_errors": c.save_errors}
        s["autopilot"] = None if self.autopilot is None else self.autopilot.stats()
        return s

    # --- tasks ---------------------------------------------------------------------------
    async def _fusion_loop(self) -> None:
        """The fusion loop: every chunk received on any input, merged in receive-time order
        (the kernel's stamps: the order they arrived in, whatever the process was doing),
        recorded, then processed inline. When it runs behind (a backlog waits: the process
        was starved, stopped, or a link delivered a burst), the chunks are processed as
        fast as the CPU allows and those that are stale and have newer ones behind them
        build no outputs; each chunk's lag behind its arrival goes with it (the outputs'
        age, recorded for replay)."""
        on_chunk, rec, notify, clock = self.pipeline.on_chunk, self.recorder, self.notify, self.clock
        stale_ms = self.cfg.timing.output_stale_s * 1e3
        pending = {name: deque() for name in self.transports}
        while True:
            await self._data.wait()
            self._data.clear()
            for name, tr in self.transports.items():
                pending[name].extend(tr.drain())
            t_slice = clock()
            while True:
                heads = [(q[0][1], name) for name, q in pending.items() if q]
                if not heads:
                    break
                name = min(heads)[1]
                data, t_rx, sender = pending[name].popleft()
                now = clock()
                lag_ms = min(max(int(round((now - t_rx) * 1e3)), 0), INPUT_LAG_MS_MAX)
                outputs = lag_ms <= stale_ms or len(heads) == 1 and not pending[name]
                if rec is not None:
                    rec.input(name, t_rx, data, input_flags(lag_ms, outputs))
                on_chunk(name, data, t_rx, lag_ms=lag_ms, outputs=outputs, sender=sender)
                notify.watchdog(t_rx)
                self._progress_s, self._lag_s = now, lag_ms * 1e-3
                if now - t_slice > FUSION_SLICE_S:
                    await asyncio.sleep(0)               # let the sockets be read
                    for n, tr in self.transports.items():
                        pending[n].extend(tr.drain())
                    t_slice = clock()

    def _accept_peer(self, name: str, sender) -> None:
        """A datagram from ``sender`` held a valid frame of the link's own device: the link
        answers it (unless pinned)."""
        tr = self.transports[name]
        if isinstance(tr, UdpTransport) and sender is not None and sender != tr.peer:
            before = tr.peer
            tr.accept_peer(sender)
            if tr.peer != before:
                log.info("input %s: answering %s:%d%s", name, sender[0], sender[1],
                         f" (was {before[0]}:{before[1]})" if before else "")

    async def _heartbeat_loop(self) -> None:
        period = 1.0 / self.cfg.output.heartbeat_rate_hz
        while True:
            sol = self.pipeline.core.solution()
            frame = self.pipeline.output.heartbeat(sol.mode if sol is not None else None,
                                                   bool(sol is not None and sol.valid),
                                                   bool(sol is not None and sol.gnss_spoofed))
            self._send(self.cfg.output_link, frame, self.clock())
            await asyncio.sleep(period)

    async def _timesync_loop(self) -> None:
        while True:
            frame = self.pipeline.output.timesync(0, int(self.clock() * 1e9))
            self._send(self.cfg.output_link, frame, self.clock())
            await asyncio.sleep(self.cfg.timing.timesync_period_s)

    async def _autopilot_loop(self) -> None:
        out = self.pipeline.output
        adopted = None
        while True:
            if self.autopilot.adopted_origin is not None and adopted is None:
                adopted = self.autopilot.adopted_origin
                if not out.adopt_origin(adopted):
                    log.warning("the autopilot's origin differs from output.origin: ODOMETRY "
                                "keeps the configured one")
            out.origin_hold = self.autopilot.origin_pending(self.clock())
            origin = out.origin if out.ever_valid else None
            # the autopilot's messages are judged on the time the fusion loop has reached
            # (a lagging daemon's backlog is no autopilot gone quiet)
            for frame in self.autopilot.poll(self.clock() - self._lag_s, origin):
                self._send(self.cfg.output_link, frame, self.clock())
            self._autopilot_wake.clear()
            try:
                await asyncio.wait_for(self._autopilot_wake.wait(), AUTOPILOT_POLL_S)
            except TimeoutError:
                pass

    def _pending_input(self, now_s: float) -> str | None:
        """A link whose received chunks wait while the fusion loop has made no progress for
        longer than the stall limit (behind but progressing is lag, not a stall)."""
        if now_s - self._progress_s <= self.cfg.health.watchdog_stall_s:
            return None
        for name, tr in self.transports.items():
            L = self.pipeline.links[name]
            if tr.stats.rx_chunks - tr.stats.rx_dropped - L.processed_chunks > 0:
                return name
        return None

    def _note_lag(self, now_s: float) -> None:
        """Say when the fusion loop falls behind its inputs, and when it has caught up."""
        if not self._behind and self._lag_s > BEHIND_WARN_S:
            self._behind = True
            text = (f"KNS: fusion {self._lag_s:.1f} s behind its inputs (CPU starved?): "
                    f"outputs aged, quiet beyond {self.cfg.output.max_age_s:g} s")
            log.warning("%s", text)
            self.pipeline.statustext(text, "warning", now_s)
            self._on_event(now_s, "lag", text)
        elif self._behind and self._lag_s < CAUGHT_UP_S:
            self._behind = False
            log.info("KNS: fusion caught up with its inputs")
            self._on_event(now_s, "lag", "KNS: fusion caught up with its inputs")

    async def _health_loop(self) -> None:
        h = self.cfg.health
        status = _Periodic(h.status_period_s)
        logline = _Periodic(h.log_period_s)
        flush = _Periodic(self.cfg.recorder.flush_period_s)
        cal = _Periodic(self.cfg.calibration.save_period_s)
        cal.next_s = self.clock() + self.cfg.calibration.save_period_s
        logline.next_s = self.clock() + h.log_period_s
        self.health_log.update(self.pipeline.codec_counts(), self.clock())
        self.health_status.update(self.pipeline.codec_counts(), self.clock())
        while True:
            await asyncio.sleep(min(HEALTH_TICK_MAX_S, h.source_timeout_s / 2))
            now = self.clock()
            self._note_lag(now)
            stalled = self._pending_input(now)
            if stalled is None:
                self.notify.watchdog(now)               # the fusion loop keeps up
                self._stalled = False
            elif not self._stalled:
                self._stalled = True
                log.error("input %s unprocessed for > %.1f s: fusion loop stalled, watchdog "
                          "pings withheld", stalled, h.watchdog_stall_s)
            counts = self.pipeline.codec_counts()
            for source, event in self.loss.update(counts, now):
                if source.endswith(NOT_NAVIGATION_SOURCES):
                    continue                     # its pace is not the vehicle's navigation
                text = f"KNS source {source} {'lost' if event == 'lost' else 'back'}"
                (log.warning if event == "lost" else log.info)("%s", text)
                self.pipeline.statustext(text, "warning" if event == "lost" else "info", now)
                self._on_event(now, "source", text)
            if status.due(now):
                self.health_status.update(counts, now)
                lost = self.loss.lost_sources()
                self.notify.status(f"{self.pipeline.status_line()} | sources "
                                   f"{format_rates(self.health_status.rates()) or 'none'}"
                                   + (f" | lost {' '.join(lost)}" if lost else ""))
            if logline.due(now):
                self.health_log.update(counts, now)
                p = self.pipeline
                a = {k: v for k, v in p.aligner.counters.items() if v and k != "released"}
                tx = {n: tr.stats.tx_dropped for n, tr in self.transports.items()
                      if tr.stats.tx_dropped}
                rx = {n: tr.stats.rx_dropped for n, tr in self.transports.items()
                      if tr.stats.rx_dropped}
                log.info("health: %s | rates %s | rejected %s | timing %s | latency %s | "
                         "dropped rx %s tx %s | autopilot %s", p.status_line(),
                         format_rates(self.health_log.rates()),
                         format_rejections(self.health_log.period_rejections), a or "ok",
                         p.latency_summary(), rx or 0, tx or 0,
                         self.autopilot.summary() if self.autopilot else "none")
            if self.recorder is not None and flush.due(now):
                self.recorder.flush()
            if self.calibration is not None and cal.due(now):
                self.save_calibration("periodic")


def _version() -> str:
    try:
        from importlib.metadata import version
        return version("kns")
    except Exception:                                   # not installed: running from source
        return "dev"


async def run_daemon(cfg: DaemonConfig, stop: asyncio.Event | None = None, **kwargs) -> App:
    """Run the daemon until ``stop`` is set (for ``kns demo`` and tests); returns the App."""
    app = App(cfg, **kwargs)
    if stop is not None:
        async def relay():
            await stop.wait()
            app.request_stop("stop event")
        task = asyncio.create_task(relay())
    try:
        await app.run()
    finally:
        if stop is not None:
            task.cancel()
    return app
