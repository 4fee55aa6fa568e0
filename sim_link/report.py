"""Monte Carlo report: table.json (SPEC §4.5), table.md beside the paper's numbers, and
plots in the style of the paper's Fig. 2. Axes of every table: x = N, y = Up, z = E."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from .observability import doppler_crlb

AXES = "x=north, y=up, z=east"
PAPER_TABLE1 = {
    "pos_at_gnss_on_m": {"x": (-2.7, 165.5), "y": (3.8, 40.3), "z": (-8.0, 295.3)},
    "pos_max_m": {"x": (-1.3, 10.1), "y": (-3.4, 12.1), "z": (-0.4, 13.2)},
}
PAPER_TABLE2 = {
    "pos_final_m": {"x": (6.8, 301.0), "y": (-0.5, 103.0), "z": (171.0, 103.0)},
    "vel_max_mps": {"x": (0.02, 1.3), "y": (0.01, 0.4), "z": (1.0, 0.17)},
}
MAX_WINDOW_DELAY_S = 30.0
ARCMIN = np.pi / (180 * 60)


def ned_to_paper(v_ned):
    """(..., 3) NED -> the paper's normal-earth axes (x = N, y = Up, z = E)."""
    v = np.asarray(v_ned, dtype=float)
    return np.stack([v[..., 0], -v[..., 2], v[..., 1]], axis=-1)


def signed_max(err, axis=0):
    """Signed value at the instant of largest magnitude along ``axis`` (NaN ignored)."""
    a = np.where(np.isfinite(err), err, 0.0)
    i = np.argmax(np.abs(a), axis=axis)
    return np.take_along_axis(a, np.expand_dims(i, axis), axis).squeeze(axis)


def _row(values_xyz):
    return {ax: {"mean": float(np.mean(values_xyz[:, i])), "std": float(np.std(values_xyz[:, i]))}
            for i, ax in enumerate("xyz")}


def nees_fraction_inside(nees_tb, dof: int, mask_t):
    """Share of the times in ``mask_t`` where the run-averaged NEES lies inside the
    two-sided 95 % chi-square bounds of dof x runs degrees of freedom."""
    runs = nees_tb.shape[1]
    lo, hi = chi2.ppf([0.025, 0.975], dof * runs) / runs
    avg = np.nanmean(nees_tb[mask_t], axis=1)
    inside = (avg >= lo) & (avg <= hi)
    return float(np.mean(inside)), float(lo), float(hi), avg


def gnss_table(res, scn, fcfg, runs, seed, wall_s):
    """table.json content for a SINS+GNSS run (Table 1 rows)."""
    tl = scn.timeline
    t = res.t_s
    t_stop = tl.gnss_lost_s if tl.gnss_lost_s is not None else np.inf
    win = (t >= tl.gnss_on_s + MAX_WINDOW_DELAY_S) & (t <= t_stop)
    pos_max = signed_max(ned_to_paper(res.pos_err_ned_m[win]), axis=0)
    vel_max = signed_max(ned_to_paper(res.vel_err_ned_mps[win]), axis=0)
    tau_end = res.tau_gnss_s[-1]
    dof = {"pos": 3, "vel": 3 if fcfg.mode == "full" else 2, "att": 3}
    consistency = {}
    for k in ("pos", "vel", "att"):
        if np.isfinite(res.nees[k][win]).any():
            frac, lo, hi, avg = nees_fraction_inside(res.nees[k], dof[k], win)
            p10, p90 = np.nanpercentile(avg, [10, 90])
            consistency[k] = {"fraction_inside_95": frac, "bounds": [lo, hi], "dof": dof[k],
                              "mean": float(np.nanmean(avg)), "p10_p90": [float(p10), float(p90)]}
    return {
        "scenario": scn.name, "config": fcfg.mode, "runs": runs, "seed": seed,
        "wall_s": round(wall_s, 2), "axes": AXES,
        "max_window": f"from {tl.gnss_on_s + MAX_WINDOW_DELAY_S:.0f} s (GNSS-on + "
                      f"{MAX_WINDOW_DELAY_S:.0f} s) to {min(t_stop, t[-1]):.0f} s",
        "rows": {"pos_at_gnss_on_m": _row(ned_to_paper(res.pos_at_gnss_on_m)),
                 "pos_max_m": _row(pos_max), "vel_max_mps": _row(vel_max)},
        "paper": {r: {ax: {"mean": m, "std": s} for ax, (m, s) in v.items()}
                  for r, v in PAPER_TABLE1.items()},
        "estimates": {"tau_gnss_s": {"mean": float(np.mean(tau_end)),
                                     "std": float(np.std(tau_end)),
                                     "truth": scn.gnss.vel_latency_s}},
        "consistency_nees": consistency,
        "gate_rejections_per_run": float(np.mean(res.gate_rejected)),
    }


def _convergence_time(t, err, threshold, t0):
    """First time after t0 from which the RMS over runs of ``err`` (R, B) stays below
    ``threshold``; None if it never does."""
    rms = np.sqrt(np.nanmean(err**2, axis=1))
    ok = (rms < threshold) & (t >= t0)
    bad_after = np.nonzero(~ok & (t >= t0))[0]
    if ok[-1] and (len(bad_after) == 0 or bad_after[-1] < len(t) - 1):
        i = bad_after[-1] + 1 if len(bad_after) else np.argmax(t >= t0)
        return float(t[i])
    return None


def rvs_table(res, scn, fcfg, runs, seed, wall_s):
    """table.json content for a SINS+RVS run (Table 2 rows)."""
    tl = scn.timeline
    t = res.t_s
    # the RVS-only windows: after GNSS is lost for good, or the scripted outages
    if tl.gnss_lost_s is not None:
        windows = [(tl.gnss_lost_s, t[-1])]
    else:
        windows = [(o.start_s, o.start_s + o.duration_s) for o in tl.gnss_outage]
    win = np.zeros(len(t), bool)
    for a, b in windows:
        win |= (t >= a) & (t < b)
    vel_max = signed_max(ned_to_paper(res.vel_err_ned_mps[win]), axis=0)
    i_end = np.nonzero(win)[0][-1]                     # last record under RVS only
    pos_final = ned_to_paper(res.pos_err_ned_m[i_end])
    traj = scn.trajectory.build()
    tt = np.concatenate([np.arange(a, b, 0.5) for a, b in windows])
    dist_m = float(np.sum(np.linalg.norm(traj.state_at(tt).v_n_mps[:, :2], axis=-1)) * 0.5)
    g_err = (res.gamma_est_rad - res.gamma_true_rad[None]) / ARCMIN     # (R, B, 3) arcmin
    tau_err = res.tau_rvs_s - scn.rvs.vel_latency_s
    estimates = {
        "tau_rvs_s": {"mean": float(np.mean(res.tau_rvs_s[-1])),
                      "std": float(np.std(res.tau_rvs_s[-1])), "truth": scn.rvs.vel_latency_s},
        "tau_gnss_s": {"mean": float(np.mean(res.tau_gnss_s[-1])),
                       "std": float(np.std(res.tau_gnss_s[-1])),
                       "truth": scn.gnss.vel_latency_s},
    }
    rows = {"pos_final_m": _row(pos_final), "vel_max_mps": _row(vel_max)}
    if np.isfinite(g_err[-1]).all():
        estimates["gamma_err_arcmin"] = {
            ax: {"mean": float(np.mean(g_err[-1, :, i])), "std": float(np.std(g_err[-1, :, i])),
                 "truth": 0.0} for i, ax in enumerate(("roll_x", "pitch_y", "yaw_z"))}
    converge = {f"gamma_{ax}_below_2arcmin_s": _convergence_time(t, g_err[..., i], 2.0, 0.0)
                for i, ax in enumerate(("x", "y", "z"))}
    converge["tau_rvs_below_0.02s_s"] = _convergence_time(t, tau_err, 0.02, 0.0)
    crlb = doppler_crlb(scn, t_to_s=float(t[-1]))
    return {
        "scenario": scn.name, "config": fcfg.mode, "runs": runs, "seed": seed,
        "wall_s": round(wall_s, 2), "axes": AXES,
        "max_window": "velocity max and final position over the RVS-only windows "
                      + ", ".join(f"{a:.0f}-{b:.0f} s" for a, b in windows),
        "rvs_distance_m": dist_m,
        "pos_final_h_sko_pct_of_distance": {
            ax: 100.0 * rows["pos_final_m"][ax]["std"] / dist_m for ax in ("x", "z")},
        "rows": rows,
        "paper": {r: {ax: {"mean": m, "std": s} for ax, (m, s) in v.items()}
                  for r, v in PAPER_TABLE2.items()},
        "estimates": estimates,
        "convergence": converge,
        # the best any unbiased estimator can do with this Doppler on this flight, even
        # knowing the INS velocity and attitude exactly (sim_link/observability.py)
        "cramer_rao_bound": {"gamma_arcmin": {ax: crlb[f"gamma_{ax[-1]}"]
                                              for ax in ("roll_x", "pitch_y", "yaw_z")},
                             "tau_rvs_s": crlb["tau_rvs"], "k_rvs": crlb["k_rvs"]},
        "gate_rejections_per_run": float(np.mean(res.gate_rejected)),
        "gnss_resets_per_run": float(np.mean(res.gnss_resets)),
    }


def table_markdown(tables: list[dict]) -> str:
    """Our rows beside the paper's, one block per configuration."""
    lines = []
    for tab in tables:
        lines.append(f"### {tab['scenario']} — `{tab['config']}` configuration, "
                     f"{tab['runs']} runs, {tab['wall_s']:.1f} s wall")
        lines.append(f"Axes: {tab['axes']}. Max window: {tab.get('max_window', '')}.\n")
        lines.append("| row | source | x MO | x SKO | y MO | y SKO | z MO | z SKO |")
        lines.append("|---|---|---|---|---|---|---|---|")
        for row, val in tab["rows"].items():
            for src, v in (("KNS", val), ("paper", tab["paper"].get(row))):
                if v is None:
                    continue
                cells = " | ".join(f"{v[a]['mean']:.2f} | {v[a]['std']:.2f}" for a in "xyz")
                lines.append(f"| {row} | {src} | {cells} |")
        if "rvs_distance_m" in tab:
            pct = tab["pos_final_h_sko_pct_of_distance"]
            lines.append(f"\nDistance flown under RVS: {tab['rvs_distance_m'] / 1000:.1f} km; "
                         f"final horizontal SKO {pct['x']:.3f} % (x), {pct['z']:.3f} % (z) of it")
        for name, e in tab["estimates"].items():
            if "mean" in e:
                lines.append(f"\n{name}: mean {e['mean']:.4f}, SKO {e['std']:.4f}, "
                             f"truth {e['truth']}")
            else:
                lines.append(f"\n{name}: " + ", ".join(
                    f"{ax} mean {v['mean']:.2f} SKO {v['std']:.2f}" for ax, v in e.items()))
        if "cramer_rao_bound" in tab:
            b = tab["cramer_rao_bound"]
            lines.append("Cramér-Rao bound (1σ, INS known exactly): gamma " + ", ".join(
                f"{ax} {v:.2f}" for ax, v in b["gamma_arcmin"].items())
                + f" arcmin; tau_rvs {b['tau_rvs_s']:.4f} s")
        for name, v in tab.get("convergence", {}).items():
            lines.append(f"convergence {name}: {v if v is None else round(v, 1)}")
        for k, c in tab.get("consistency_nees", {}).items():
            lines.append(f"NEES {k} ({c['dof']} dof): run-average inside the 95 % bounds "
                         f"[{c['bounds'][0]:.2f}, {c['bounds'][1]:.2f}] for "
                         f"{100 * c['fraction_inside_95']:.0f} % of the window; mean "
                         f"{c['mean']:.2f}, 10-90 % of the window {c['p10_p90'][0]:.2f}-"
                         f"{c['p10_p90'][1]:.2f}")
        lines.append("")
    return "\n".join(lines)


def write_plots(res, scn, out_dir: Path, tag: str) -> list[Path]:
    """Fig. 2 style: errors vs time with the ±1σ envelope over the runs and the filter's
    own ±1σ; the latency estimate; the run-averaged NEES."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = res.t_s
    panels = [("position error, m", ned_to_paper(res.pos_err_ned_m),
               ned_to_paper(res.pos_sigma_m), 1.0),
              ("velocity error, m/s", ned_to_paper(res.vel_err_ned_mps),
               ned_to_paper(res.vel_sigma_mps), 1.0),
              ("attitude error, arcmin", ned_to_paper(res.att_err_rad),
               ned_to_paper(res.att_sigma_rad), 180 / np.pi * 60)]
    fig, axs = plt.subplots(4, 3, figsize=(15, 12), sharex=True)
    for r, (label, err, sig, k) in enumerate(panels):
        for c, ax_name in enumerate("xyz"):
            a = axs[r, c]
            e = err[..., c] * k
            m, s = np.nanmean(e, axis=1), np.nanstd(e, axis=1)
            fs = np.abs(np.nanmean(np.abs(sig[..., c]), axis=1)) * k
            for i in range(min(5, e.shape[1])):
                a.plot(t, e[:, i], lw=0.4, color="0.7")
            a.plot(t, m, color="C0", label="mean over runs")
            a.fill_between(t, m - s, m + s, color="C0", alpha=0.25, label="±1σ over runs")
            a.plot(t, fs, "C3--", lw=1, label="filter ±1σ")
            a.plot(t, -fs, "C3--", lw=1)
            a.axvline(scn.timeline.gnss_on_s, color="k", lw=0.5)
            a.set_title(f"{label} — {ax_name}")
            a.set_ylim(*np.nanpercentile(np.concatenate([m - 3 * s, m + 3 * s]), [1, 99]))
    axs[0, 0].legend(fontsize=7)
    tau = res.tau_gnss_s
    a = axs[3, 0]
    m, s = np.nanmean(tau, axis=1), np.nanstd(tau, axis=1)
    a.plot(t, m, label="tau_gnss estimate (mean)")
    a.fill_between(t, m - s, m + s, alpha=0.3, label="±1σ")
    a.axhline(scn.gnss.vel_latency_s, color="k", ls=":", label="truth")
    a.set_title("GNSS velocity latency, s")
    a.legend(fontsize=7)
    for c, k in enumerate(("pos", "att"), start=1):
        a = axs[3, c]
        avg = np.nanmean(res.nees[k], axis=1)
        a.semilogy(t, avg, label=f"NEES {k}, run average")
        a.axhline(3, color="k", ls=":", label="dof = 3")
        a.set_title(f"NEES {k}")
        a.legend(fontsize=7)
    for a in axs[3]:
        a.set_xlabel("time, s")
    fig.suptitle(f"{scn.name} / {tag}: {res.pos_err_ned_m.shape[1]} runs "
                 f"(axes x = N, y = Up, z = E)")
    fig.tight_layout()
    path = out_dir / f"fig2_{scn.name}_{tag}.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return [path]


def write_rvs_plots(res, scn, out_dir: Path, tag: str) -> list[Path]:
    """Fig. 3 style: velocity errors with the ±1σ envelope over the runs, and the
    misalignment estimates against truth; plus the RVS latency estimate."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = res.t_s
    fig, axs = plt.subplots(3, 3, figsize=(15, 10), sharex=True)
    vel = ned_to_paper(res.vel_err_ned_mps)
    for c, ax_name in enumerate("xyz"):
        a = axs[0, c]
        e = vel[..., c]
        m, sd = np.nanmean(e, axis=1), np.nanstd(e, axis=1)
        a.plot(t, m, label="mean over runs")
        a.fill_between(t, m - sd, m + sd, alpha=0.3, label="±1σ over runs")
        for x in (scn.timeline.gnss_on_s, scn.timeline.gnss_lost_s):
            if x is not None:
                a.axvline(x, color="k", lw=0.5)
        a.set_title(f"velocity error, m/s — {ax_name}")
        a.set_ylim(-1.0, 1.0)
    axs[0, 0].legend(fontsize=7)
    for c, name in enumerate(("x (roll)", "y (pitch)", "z (yaw)")):
        a = axs[1, c]
        est, tru = res.gamma_est_rad[..., c] / ARCMIN, res.gamma_true_rad[:, c] / ARCMIN
        for i in range(min(4, est.shape[1])):
            a.plot(t, est[:, i], color=f"C{i}", lw=0.8)
            a.axhline(tru[i], color=f"C{i}", ls=":", lw=0.8)
        a.set_title(f"gamma {name}: estimates, truth dotted, arcmin", fontsize=9)
        a = axs[2, c]
        err = est - tru[None]
        m, sd = np.nanmean(err, axis=1), np.nanstd(err, axis=1)
        a.plot(t, m)
        a.fill_between(t, m - sd, m + sd, alpha=0.3)
        a.plot(t, np.nanmean(res.gamma_sigma_rad[..., c], axis=1) / ARCMIN, "C3--", lw=1,
               label="filter 1σ")
        a.set_ylim(-10, 10)
        a.set_title(f"gamma {name} error, arcmin (±1σ over runs)")
        a.set_xlabel("time, s")
    axs[2, 0].legend(fontsize=7)
    fig.suptitle(f"{scn.name} / {tag}: {vel.shape[1]} runs (axes x = N, y = Up, z = E)")
    fig.tight_layout()
    path = out_dir / f"fig3_{scn.name}_{tag}.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return [path]


def write_report(tables, results, scn, out_dir) -> list[Path]:
    """table.json (the first configuration's table, the others under "configs"),
    table.md and the plots."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    main = dict(tables[0])
    main["configs"] = {t["config"]: t for t in tables}
    (out / "table.json").write_text(json.dumps(main, indent=2))
    (out / "table.md").write_text(table_markdown(tables))
    paths = [out / "table.json", out / "table.md"]
    for tab, res in zip(tables, results):
        paths += write_plots(res, scn, out, tab["config"])
        if "rvs_distance_m" in tab:
            paths += write_rvs_plots(res, scn, out, tab["config"])
    return paths
