"""Monte Carlo bench: many simulated flights at once (a batch per worker process), the
filter under test fed by the truth sensor models, errors recorded against truth."""
from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from kns_service.aiding.gnss import GnssEpoch
from kns_service.aiding.gnss_control import GnssControl
from kns_service.aiding.rvs_control import RvsControl
from kns_service.aiding.spoofing import SpoofMonitor, independent_aid
from kns_service.aiding.terrain import FlatTerrain
from kns_service.nav import earth
from kns_service.nav.alignment import gyrocompass, level
from kns_service.nav.attitude import attitude_error_psi, euler_to_quat, quat_to_dcm
from kns_service.nav.filter import FilterConfig, NavFilter
from kns_service.nav.strapdown import NavState

from .scenario import Scenario
from .sensors import GnssErrorModel, ImuErrorModel, RvsErrorModel

RECORD_DT_S = 1.0
CHUNK_STEPS = 500


MODE_CODES = {"inertial": 0, "gnss": 1, "rvs": 2}


@dataclass
class BatchResult:
    """Recorded results of one batch: ``series`` arrays have the record-time axis first
    (R, B, ...), ``per_run`` arrays the run axis (B, ...). Entries are also attributes:

    series   pos_err_ned_m, vel_err_ned_mps, att_err_rad (psi_n), pos_sigma_m,
             vel_sigma_mps, att_sigma_rad (the filter's own 1-sigma), tau_gnss_s,
             tau_rvs_s, gamma_est_rad, gamma_sigma_rad, mode (MODE_CODES)
    nees     block -> (R, B)
    per_run  pos_at_gnss_on_m, gamma_true_rad, gate_rejected, gnss_resets, spoof_detected_s
             (first detection, NaN: none), spoof_onset_s, spoof_detections, spoof_g_max
             (the largest pull statistic), and
             <measurement>_rejected
    """

    t_s: np.ndarray
    series: dict
    nees: dict
    per_run: dict

    def __getattr__(self, name):
        for d in ("series", "per_run"):
            table = self.__dict__.get(d, {})
            if name in table:
                return table[name]
        raise AttributeError(name)

    @property
    def rejected_by(self) -> dict:
        return {k[: -len("_rejected")]: v for k, v in self.per_run.items()
                if k.endswith("_rejected") and k != "gate_rejected"}


def _align(scn: Scenario, traj, imu: ImuErrorModel, rng, B: int) -> NavState:
    """Initial INS state: stationary levelling (and gyrocompassing) on the simulated IMU
    output at the start pose, heading otherwise from config with its error, position with
    its error; velocity the truth's (zero at rest; a moving start is handed its velocity,
    as an air launch from a carrier)."""
    ini = scn.initial
    rate = scn.timeline.imu_rate_hz
    st = traj.state_at(np.array([0.0]))
    n = int(ini.alignment_s * rate)
    w_true = st.omega_ib_b_radps[0] / rate
    f_true = st.f_b_mps2[0] / rate
    dth, dv = imu.corrupt(np.broadcast_to(w_true, (n, 3)), np.broadcast_to(f_true, (n, 3)),
                          1.0 / rate)
    f_mean = dv.mean(axis=0) * rate
    w_mean = dth.mean(axis=0) * rate
    roll, pitch = level(f_mean)
    if ini.heading_source == "gyrocompass":
        yaw = gyrocompass(f_mean, w_mean)
    else:
        yaw = st.euler_rad[0, 2] + np.radians(ini.heading_sigma_deg) * rng.standard_normal(B)
    q = euler_to_quat(np.stack([roll, pitch, yaw], axis=-1))
    r_n, r_e = earth.radii_m(st.lat_rad[0])
    d = rng.standard_normal((B, 3)) * [ini.pos_h_sigma_m, ini.pos_h_sigma_m, ini.pos_v_sigma_m]
    lat = st.lat_rad[0] + d[:, 0] / (r_n + st.h_m[0])
    lon = st.lon_rad[0] + d[:, 1] / ((r_e + st.h_m[0]) * np.cos(st.lat_rad[0]))
    return NavState(lat, lon, st.h_m[0] - d[:, 2], np.repeat(st.v_n_mps, B, axis=0), q)


def _sigma(P, layout, block, size=3):
    if block not in layout:
        return np.full((P.shape[0], size), np.nan)
    sl = layout[block]
    return np.sqrt(np.diagonal(P[:, sl, sl], axis1=-2, axis2=-1))


def _nees(err, P, layout, block):
    if block not in layout:
        return np.full(err.shape[0], np.nan)
    sl = layout[block]
    e = err[:, : sl.stop - sl.start]
    return np.einsum("bi,bij,bj->b", e, np.linalg.inv(P[:, sl, sl]), e)


def _apply_gnss_faults(gb, faults) -> None:
    """Add the scripted position offsets to the GNSS output, in place."""
    for fault in faults:
        inside = (gb.t_s >= fault.start_s) & (gb.t_s < fault.start_s + fault.duration_s)
        if not inside.any():
            continue
        d = np.asarray(fault.pos_offset_ned_m)
        r_n, r_e = earth.radii_m(gb.lat_rad[inside])
        gb.lat_rad[inside] += d[0] / (r_n + gb.h_m[inside])
        gb.lon_rad[inside] += d[1] / ((r_e + gb.h_m[inside]) * np.cos(gb.lat_rad[inside]))
        gb.h_m[inside] -= d[2]
        gb.pos_err_ned_m[inside] += d


def _epochs(t0_s, t1_s, rate_hz, windows=()):
    """Epoch times from t0 to t1 at rate_hz, outside the (start, duration) windows."""
    t = np.arange(np.ceil(t0_s * rate_hz), np.floor(t1_s * rate_hz) + 0.5) / rate_hz
    for w in windows:
        t = t[(t < w.start_s) | (t >= w.start_s + w.duration_s)]
    return t


def run_batch(scn: Scenario, fcfg: FilterConfig, batch: int, seed, progress=None) -> BatchResult:
    """Fly ``batch`` realizations of the scenario through the filter."""
    rng = np.random.default_rng(seed)
    traj = scn.trajectory.build()
    tl = scn.timeline
    rate = tl.imu_rate_hz
    dt = 1.0 / rate
    t, dth_true, dv_true = traj.imu_increments(rate)
    n_steps = len(dth_true)
    imu = ImuErrorModel(scn.imu, batch, rng)
    nav0 = _align(scn, traj, imu, rng, batch)
    gnss = GnssErrorModel(scn.gnss, batch, rng)
    t_end = t[-1]
    gnss_end = t_end if tl.gnss_lost_s is None else min(t_end, tl.gnss_lost_s - 1e-9)
    gnss_t = _epochs(tl.gnss_on_s, gnss_end, scn.gnss.rate_hz, tl.gnss_outage)
    gb = gnss.measure(traj, gnss_t, tl.gnss_threat)
    _apply_gnss_faults(gb, tl.gnss_fault)
    gnss_step = {int(round(tj * rate)): j for j, tj in enumerate(gnss_t)}
    monitor = SpoofMonitor(fcfg.spoofing, batch)
    rvs_model = rvs_step = rb = rvs_control = None
    if tl.rvs_on_s is not None:
        rvs_model = RvsErrorModel(scn.rvs, batch, rng)
        rvs_t = _epochs(max(tl.rvs_on_s, 1.0), t_end, scn.rvs.rate_hz)
        rb = rvs_model.measure(traj, rvs_t)
        rvs_step = {int(round(tj * rate)): j for j, tj in enumerate(rvs_t)}
        rvs_control = RvsControl(fcfg, batch, FlatTerrain(scn.rvs.terrain_elevation_m),
                                 monitor=monitor)
    rec_every = int(round(RECORD_DT_S * rate))
    rec_steps = np.arange(rec_every, n_steps + 1, rec_every)
    R = len(rec_steps)
    truth = traj.state_at(t[rec_steps])
    f32 = np.float32
    ser = {k: np.full((R, batch, 3), np.nan, f32) for k in
           ("pos_err_ned_m", "vel_err_ned_mps", "att_err_rad", "pos_sigma_m", "vel_sigma_mps",
            "att_sigma_rad", "gamma_est_rad", "gamma_sigma_rad")}
    for k in ("tau_gnss_s", "tau_rvs_s"):
        ser[k] = np.full((R, batch), np.nan, f32)
    ser["mode"] = np.zeros((R, batch), np.int8)
    nees = {k: np.full((R, batch), np.nan, f32) for k in ("pos", "vel", "att")}
    pos_on = np.full((batch, 3), np.nan)
    filt = NavFilter(fcfg, nav0, dt)
    control = GnssControl(fcfg, batch, monitor=monitor)
    L = filt.layout
    vel_block = "dv" if "dv" in L else "dv_h"
    nv = 3 if vel_block == "dv" else 2
    last_gnss = np.full(batch, -np.inf)
    last_rvs = np.full(batch, -np.inf)
    gnss_started = False
    r = 0
    for k0 in range(0, n_steps, CHUNK_STEPS):
        k1 = min(k0 + CHUNK_STEPS, n_steps)
        dth, dv = imu.corrupt(dth_true[k0:k1], dv_true[k0:k1], dt)
        for kk in range(k1 - k0):
            s = filt.propagate(dth[kk], dv[kk], dt)
            step = k0 + kk + 1
            t_now = step * dt
            j = gnss_step.get(step)
            if j is not None:
                ep = GnssEpoch(gnss_t[j], gb.lat_rad[j], gb.lon_rad[j], gb.h_m[j],
                               gb.v_n_mps[j], gb.valid[j], gb.sigma_h_m[j], gb.sigma_v_m[j],
                               gb.sigma_vel_mps[j])
                if not gnss_started:
                    st = traj.state_at(np.array([gnss_t[j]]))
                    pos_on = earth.position_error_ned_m(s.lat_rad, s.lon_rad, s.h_m,
                                                        st.lat_rad, st.lon_rad, st.h_m)
                    gnss_started = True
                control.handle(filt, ep, aid=independent_aid(filt, t_now))
                last_gnss = np.where(ep.valid & ~monitor.suspected, t_now, last_gnss)
                s = filt.ins.state
            j = None if rvs_step is None else rvs_step.get(step)
            if j is not None:
                gnss_active = t_now - last_gnss <= fcfg.gnss_gap_reset_s
                rvs_control.altitude(filt, rb.t_s[j], rb.height_m[j], rb.valid[j], gnss_active)
                fused = rvs_control.doppler(filt, rb.t_s[j], rb.vx_a_mps[j], rb.vz_a_mps[j],
                                            rb.valid[j], gnss_active)
                last_rvs = np.where(fused, t_now, last_rvs)
                s = filt.ins.state
            if r < R and step == rec_steps[r]:
                i = r
                pe = earth.position_error_ned_m(s.lat_rad, s.lon_rad, s.h_m, truth.lat_rad[i],
                                                truth.lon_rad[i], truth.h_m[i])
                ve = s.v_n_mps - truth.v_n_mps[i]
                ae = attitude_error_psi(quat_to_dcm(s.q_nb), truth.C_nb[i])
                ser["pos_err_ned_m"][i], ser["vel_err_ned_mps"][i] = pe, ve
                ser["att_err_rad"][i] = ae
                ser["pos_sigma_m"][i] = _sigma(filt.P, L, "dr")
                ser["vel_sigma_mps"][i, :, :nv] = _sigma(filt.P, L, vel_block, nv)
                ser["att_sigma_rad"][i] = _sigma(filt.P, L, "psi")
                ser["gamma_est_rad"][i] = filt.est.extra["gamma"]
                ser["gamma_sigma_rad"][i] = _sigma(filt.P, L, "gamma")
                ser["tau_gnss_s"][i] = filt.est.tau_gnss_s
                ser["tau_rvs_s"][i] = filt.est.extra["tau_rvs"][:, 0]
                ser["mode"][i] = np.where(t_now - last_gnss <= fcfg.gnss_gap_reset_s,
                                          MODE_CODES["gnss"],
                                          np.where(t_now - last_rvs <= 1.0, MODE_CODES["rvs"],
                                                   MODE_CODES["inertial"]))
                nees["pos"][i] = _nees(pe, filt.P, L, "dr")
                nees["vel"][i] = _nees(ve, filt.P, L, vel_block)
                nees["att"][i] = _nees(ae, filt.P, L, "psi")
                r += 1
        if progress is not None:
            progress.put(k1 - k0)
    per_run = {"pos_at_gnss_on_m": pos_on, "gate_rejected": filt.counters["gate_rejected"],
               "gnss_resets": control.resets,
               "spoof_detected_s": monitor.detected_s, "spoof_onset_s": monitor.onset_s,
               "spoof_detections": monitor.detections, "spoof_g_max": monitor.g_max,
               "gamma_true_rad": (rvs_model.gamma_a_rad if rvs_model is not None
                                  else np.full((batch, 3), np.nan))}
    per_run.update({k: v for k, v in filt.counters.items() if k.endswith("_rejected")})
    return BatchResult(t[rec_steps], ser, nees, per_run)


def _worker(args):
    scn, fcfg, batch, seed, queue = args
    return run_batch(scn, fcfg, batch, seed, queue)


def _concat(results: list[BatchResult]) -> BatchResult:
    first = results[0]
    return BatchResult(first.t_s,
                       {k: np.concatenate([r.series[k] for r in results], 1) for k in first.series},
                       {k: np.concatenate([r.nees[k] for r in results], 1) for k in first.nees},
                       {k: np.concatenate([r.per_run[k] for r in results], 0)
                        for k in first.per_run})


def run_montecarlo(scn: Scenario, fcfg: FilterConfig, runs: int, seed: int = 1,
                   workers: int = 2, show_progress: bool = True) -> tuple[BatchResult, float]:
    """All runs, split into one batch per worker process; returns (result, wall_s)."""
    t0 = time.perf_counter()
    workers = max(1, min(workers, runs))
    sizes = [runs // workers + (1 if i < runs % workers else 0) for i in range(workers)]
    seeds = np.random.SeedSequence(seed).spawn(workers)
    n_steps = int(round(scn.trajectory.duration_s * scn.timeline.imu_rate_hz))
    if workers == 1:
        res = [run_batch(scn, fcfg, sizes[0], seeds[0])]
    else:
        import multiprocessing as mp

        from tqdm import tqdm
        ctx = mp.get_context("fork")
        with ctx.Manager() as manager, ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            queue = manager.Queue()
            futs = [pool.submit(_worker, (scn, fcfg, b, s, queue)) for b, s in zip(sizes, seeds)]
            with tqdm(total=n_steps * workers, unit="step", disable=not show_progress, mininterval=2.0,
                      desc=f"{scn.name} {fcfg.mode} x{runs}") as bar:
                done = 0
                while done < n_steps * workers:
                    if all(f.done() for f in futs) and queue.empty():
                        break
                    try:
                        k = queue.get(timeout=0.5)
                    except Exception:
                        continue
                    done += k
                    bar.update(k)
            res = [f.result() for f in futs]
    return _concat(res), time.perf_counter() - t0
