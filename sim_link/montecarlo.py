"""Monte Carlo bench: many simulated flights at once (a batch per worker process), the
filter under test fed by the truth sensor models, errors recorded against truth."""
from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from kns_service.aiding.gnss import GnssEpoch
from kns_service.aiding.gnss_control import GnssControl
from kns_service.nav import earth
from kns_service.nav.alignment import gyrocompass, level
from kns_service.nav.attitude import attitude_error_psi, euler_to_quat, quat_to_dcm
from kns_service.nav.filter import FilterConfig, NavFilter
from kns_service.nav.strapdown import NavState

from .scenario import Scenario
from .sensors import GnssErrorModel, ImuErrorModel

RECORD_DT_S = 1.0
CHUNK_STEPS = 500


@dataclass
class BatchResult:
    """Recorded errors of one batch, time axis first (float32 to keep memory small)."""

    t_s: np.ndarray                 # (R,)
    pos_err_ned_m: np.ndarray       # (R, B, 3)
    vel_err_ned_mps: np.ndarray     # (R, B, 3)
    att_err_rad: np.ndarray         # (R, B, 3) psi_n
    pos_sigma_m: np.ndarray         # (R, B, 3) filter's own 1-sigma (NaN if not estimated)
    vel_sigma_mps: np.ndarray
    att_sigma_rad: np.ndarray
    nees: dict                      # block -> (R, B)
    tau_gnss_s: np.ndarray          # (R, B)
    pos_at_gnss_on_m: np.ndarray    # (B, 3)
    gate_rejected: np.ndarray       # (B,)
    rejected_by: dict               # measurement name -> (B,) gate rejections
    gnss_resets: np.ndarray         # (B,) re-acquisitions after repeated rejections


def _align(scn: Scenario, traj, imu: ImuErrorModel, rng, B: int) -> NavState:
    """Initial INS state: stationary levelling (and gyrocompassing) on the simulated IMU
    output at the start pose, heading otherwise from config with its error, position with
    its error; at rest, so velocity is zero."""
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
    return NavState(lat, lon, st.h_m[0] - d[:, 2], np.zeros((B, 3)), q)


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


def run_batch(scn: Scenario, fcfg: FilterConfig, batch: int, seed, progress=None) -> BatchResult:
    """Fly ``batch`` realizations of the scenario through the filter."""
    rng = np.random.default_rng(seed)
    traj = scn.trajectory.build()
    rate = scn.timeline.imu_rate_hz
    dt = 1.0 / rate
    t, dth_true, dv_true = traj.imu_increments(rate)
    n_steps = len(dth_true)
    imu = ImuErrorModel(scn.imu, batch, rng)
    nav0 = _align(scn, traj, imu, rng, batch)
    gnss = GnssErrorModel(scn.gnss, batch, rng)
    tl = scn.timeline
    t_end = t[-1]
    gnss_t = np.arange(np.ceil(tl.gnss_on_s), np.floor(t_end) + 0.5, 1.0 / scn.gnss.rate_hz)
    if tl.gnss_lost_s is not None:
        gnss_t = gnss_t[gnss_t < tl.gnss_lost_s]
    gb = gnss.measure(traj, gnss_t)
    _apply_gnss_faults(gb, tl.gnss_fault)
    gnss_step = {int(round(tj * rate)): j for j, tj in enumerate(gnss_t)}
    rec_every = int(round(RECORD_DT_S * rate))
    rec_steps = np.arange(rec_every, n_steps + 1, rec_every)
    R = len(rec_steps)
    truth = traj.state_at(t[rec_steps])
    f32 = np.float32
    out = {k: np.full((R, batch, 3), np.nan, f32) for k in
           ("pos", "vel", "att", "spos", "svel", "satt")}
    nees = {k: np.full((R, batch), np.nan, f32) for k in ("pos", "vel", "att")}
    tau = np.full((R, batch), np.nan, f32)
    pos_on = np.full((batch, 3), np.nan)
    filt = NavFilter(fcfg, nav0, dt)
    control = GnssControl(fcfg, batch)
    L = filt.layout
    vel_block = "dv" if "dv" in L else "dv_h"
    r = 0
    gnss_started = False
    for k0 in range(0, n_steps, CHUNK_STEPS):
        k1 = min(k0 + CHUNK_STEPS, n_steps)
        dth, dv = imu.corrupt(dth_true[k0:k1], dv_true[k0:k1], dt)
        for kk in range(k1 - k0):
            s = filt.propagate(dth[kk], dv[kk], dt)
            step = k0 + kk + 1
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
                control.handle(filt, ep)
                s = filt.ins.state
            if r < R and step == rec_steps[r]:
                i = r
                pe = earth.position_error_ned_m(s.lat_rad, s.lon_rad, s.h_m, truth.lat_rad[i],
                                                truth.lon_rad[i], truth.h_m[i])
                ve = s.v_n_mps - truth.v_n_mps[i]
                ae = attitude_error_psi(quat_to_dcm(s.q_nb), truth.C_nb[i])
                out["pos"][i], out["vel"][i], out["att"][i] = pe, ve, ae
                out["spos"][i] = _sigma(filt.P, L, "dr")
                out["svel"][i, :, : 3 if vel_block == "dv" else 2] = _sigma(
                    filt.P, L, vel_block, 3 if vel_block == "dv" else 2)
                out["satt"][i] = _sigma(filt.P, L, "psi")
                nees["pos"][i] = _nees(pe, filt.P, L, "dr")
                nees["vel"][i] = _nees(ve, filt.P, L, vel_block)
                nees["att"][i] = _nees(ae, filt.P, L, "psi")
                tau[i] = filt.est.tau_gnss_s
                r += 1
        if progress is not None:
            progress.put(k1 - k0)
    return BatchResult(t[rec_steps], out["pos"], out["vel"], out["att"], out["spos"],
                       out["svel"], out["satt"], nees, tau, pos_on,
                       filt.counters["gate_rejected"],
                       {k[: -len("_rejected")]: v for k, v in filt.counters.items()
                        if k.endswith("_rejected") and k != "gate_rejected"},
                       control.resets)


def _worker(args):
    scn, fcfg, batch, seed, queue = args
    return run_batch(scn, fcfg, batch, seed, queue)


def _concat(results: list[BatchResult]) -> BatchResult:
    first = results[0]
    cat = lambda name, axis: np.concatenate([getattr(r, name) for r in results], axis=axis)
    return BatchResult(first.t_s, cat("pos_err_ned_m", 1), cat("vel_err_ned_mps", 1),
                       cat("att_err_rad", 1), cat("pos_sigma_m", 1), cat("vel_sigma_mps", 1),
                       cat("att_sigma_rad", 1),
                       {k: np.concatenate([r.nees[k] for r in results], 1) for k in first.nees},
                       cat("tau_gnss_s", 1), cat("pos_at_gnss_on_m", 0),
                       cat("gate_rejected", 0),
                       {k: np.concatenate([r.rejected_by[k] for r in results])
                        for k in first.rejected_by},
                       cat("gnss_resets", 0))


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
