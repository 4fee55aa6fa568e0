"""CPU cost and memory of the fusion core's rollback at a spoofing detection
(kns_service.rollback, docs/spoofing.md): the paper-rvs vehicle flown through FusionCore
(IMU 100 Hz, Doppler and radar 10 Hz, GNSS 10 Hz), a detection declared with its onset
``span`` s before (the monitor's public entry for refused fixes, the Doppler as witness),
then the push of the next sample timed -- the restore of the snapshot and the re-run of
every sample since. Prints one JSON object:

- ``rollback_ms`` per span (15, 30, 60 s: the default horizon at 100 Hz): wall time of
  that push (``time.perf_counter``; the re-run scales with the IMU rate: x10 at 1 kHz);
- ``x_real_time``: re-run flight seconds per second of CPU;
- ``history_samples``, ``history_kb``: what the history holds at the 60 s horizon (samples,
  and their pickled size with the snapshots);
- ``per_sample_us_with`` / ``_without``: the mean cost of ``FusionCore.push`` over the
  flight with the history kept and with ``rollback_max_s = 0``.
"""
from __future__ import annotations

import json
import pickle
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from kns_service.fusion import FusionConfig, FusionCore  # noqa: E402
from sim_link.scenario import load_scenario  # noqa: E402
from sim_link.stream import SimulatedFlight  # noqa: E402

SPANS_S = (15.0, 30.0, 60.0)
DETECT_AT_S = 300.0


def _samples(end_s: float):
    scn = load_scenario("paper-rvs")
    scn = replace(scn, timeline=replace(scn.timeline, gnss_on_s=0.0, gnss_lost_s=None))
    out = []
    for t_s, s in SimulatedFlight(scn, seed=2).samples():
        if t_s > end_s:
            break
        out.append((t_s, s))
    return scn, out


def _core(scn, rollback_max_s: float) -> FusionCore:
    cfg = FusionConfig(terrain=replace(FusionConfig().terrain,
                                       elevation_m=scn.rvs.terrain_elevation_m))
    f = cfg.filter
    return FusionCore(replace(cfg, filter=replace(f, spoofing=replace(
        f.spoofing, rollback_max_s=rollback_max_s))))


def _fly(core, samples) -> float:
    t0 = time.process_time()
    for t_s, s in samples:
        core.push(s, t_s)
    return (time.process_time() - t0) / len(samples) * 1e6


def main() -> None:
    scn, samples = _samples(DETECT_AT_S + 1.0)
    before = [(t, s) for t, s in samples if t <= DETECT_AT_S]
    after = [(t, s) for t, s in samples if t > DETECT_AT_S]
    out = {"rollback_ms": {}, "x_real_time": {}}
    out["per_sample_us_without"] = _fly(_core(scn, 0.0), before)
    for span in SPANS_S:
        core = _core(scn, max(SPANS_S))
        per = _fly(core, before)
        out.setdefault("per_sample_us_with", per)
        if span == max(SPANS_S):
            h = core._history
            out["history_samples"] = len(h._samples)
            out["history_kb"] = round(len(pickle.dumps((h._samples, h._snapshots))) / 1024)
        mon = core.spoof
        mon.refused_fixes(DETECT_AT_S, np.array([DETECT_AT_S - span]), np.array([True]),
                          ["Doppler velocity"])
        t0 = time.perf_counter()
        core.push(after[0][1], after[0][0])
        dt = time.perf_counter() - t0
        assert core.counters["rollbacks"] == 1, core.counters
        out["rollback_ms"][f"{span:g}"] = round(dt * 1e3, 1)
        out["x_real_time"][f"{span:g}"] = round(span / dt, 1)
    out["per_sample_us_with"] = round(out["per_sample_us_with"], 1)
    out["per_sample_us_without"] = round(out["per_sample_us_without"], 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
