"""The ``dataset`` analysis of ``evaluate.py``: a folder in the Georgia Tech 2024 layout (Molinaro et al., Nature
2024; never shipped here) -> the exo policy's torque at a torque limit from each trial's measured hip kinematics,
per speed: peak torque, peak power and the lag behind the biological hip moment (paper Fig. 6).

``discover_gt_trials`` finds the trials (``ROOT/<subject>/<trial>/<file>.csv``, the files in ``GT_FILES``),
``load_gt_trial`` reads and resamples one to 50 Hz, ``analyse_gt_trial`` runs the policy over it,
``analyse_dataset`` does all and pools them per speed, ``dataset_markdown`` and ``dataset_figure`` are the table
and Fig. 6. The functions taking ``args`` read the ``dataset`` job's options, ``evaluate.DatasetArgs`` (a
dataclass: ``analyse_dataset`` records its fields). NumPy and SciPy; torch only to read a stage checkpoint given
as the policy (``smat.export``).
"""

from __future__ import annotations

import fnmatch
import math
import re
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import numpy as np
from matplotlib.figure import Figure

from exo_device.contract import CONTROL_DT_S, EXO_OBS_LAYOUT, ExoPolicy
from smat.gait_analysis import (
    EvaluationError, contiguous_runs, cycle_metrics, finite_mean, group_profiles, normalize_cycles, phase_lag,
    require_cycles, run_exo_policy, segment_cycles, stats,
)
from smat.report import (
    FIG6_SIZE_IN, SPEED_COLORS, fmt_mean_sd, fmt_num, fmt_range, markdown_table, natural_key, new_figure,
    plot_mean_band, read_csv_columns, style_cycle_axis, table_color,
)

# Open-data validation (paper Sec. III-C, Fig. 6): ranges over the three speeds, at a 15 N m limit.
PAPER_OPEN_DATA = dict(limit_nm=15.0, peak_torque_nm=(11.6, 12.3), peak_power_w=(38.0, 67.0),
                       lag_pct=(9.0, 20.0), lag_ms=(156.0, 210.0))

# Georgia Tech 2024 dataset (Molinaro et al., Nature 2024), 200 Hz per-trial CSVs. Per file kind: the
# file name stem and the columns read (`time` in s; angles in deg; velocities in deg/s; moments in
# N m/kg). The hip moment is taken as flexion positive (OpenSim inverse-dynamics convention: the
# generalized force along the `hip_flexion_*` coordinate), the same sign as the angle; flip with
# `--moment-sign -1` for a copy that stores extension positive.
GT_FILES: dict[str, tuple[str, dict[str, str]]] = {
    "angle": ("angle_filt", {"time": "time", "q_r": "hip_flexion_r", "q_l": "hip_flexion_l"}),
    "velocity": ("velocity", {"time": "time", "dq_r": "hip_flexion_r_velocity",
                              "dq_l": "hip_flexion_l_velocity"}),
    "moment": ("moment_filt_bio", {"time": "time", "m_r": "hip_flexion_r_moment",
                                   "m_l": "hip_flexion_l_moment"}),
}
# Trials without an exo (no `moment_filt_bio`) store the biological moment as `moment_filt`.
GT_MOMENT_FALLBACK = "moment_filt"
GT_SPEED_RE = re.compile(r"_(\d+)-(\d+)(?=_|$)")  # normal_walk_1_1-2_on -> 1.2 m/s
GT_MAX_GAP_S = 0.1  # interior NaN runs up to this long are linearly interpolated


def _find_gt_file(trial_dir: Path, subject: str, stem: str) -> Optional[Path]:
    exact = [trial_dir / f"{subject}_{trial_dir.name}_{stem}.csv", trial_dir / f"{stem}.csv",
             trial_dir / f"{trial_dir.name}_{stem}.csv"]
    for p in exact:
        if p.is_file():
            return p
    loose = sorted(trial_dir.glob(f"*_{stem}.csv"))
    if len(loose) > 1:
        raise EvaluationError(f"{trial_dir}: several files could be the {stem!r} file: {[p.name for p in loose]}")
    return loose[0] if loose else None


def discover_gt_trials(root: Path, trial_glob: str, speeds_m_s: Sequence[float]) -> tuple[list[dict], list[str]]:
    """Trials (subject, trial, speed, folder) under ``root``; EvaluationError on an unknown layout.

    A trial folder is any folder holding an ``angle_filt`` file; its parent folder names the subject and
    must lie inside ``root`` (ROOT/<subject>/<trial>/). Trials matching ``trial_glob`` whose speed is not
    in ``speeds_m_s`` (or has no speed in the name) are listed as skipped.
    """
    root = Path(root)
    if not root.is_dir():
        raise EvaluationError(f"{root}: dataset folder not found")
    layout = ("expected ROOT/<subject>/<trial>/angle_filt.csv (or <subject>_<trial>_angle_filt.csv), "
              "e.g. ROOT/AB01/normal_walk_1_1-2_on/angle_filt.csv")
    stem = GT_FILES["angle"][0]
    trial_dirs = sorted({p.parent for p in root.rglob(f"*{stem}.csv")
                         if p.name == f"{stem}.csv" or p.name.endswith(f"_{stem}.csv")})
    if not trial_dirs:
        raise EvaluationError(f"{root}: unknown dataset layout - no {stem}.csv files found; {layout}")
    trials, skipped = [], []
    for d in trial_dirs:
        rel = d.relative_to(root)
        if len(rel.parts) < 2:
            raise EvaluationError(f"{d}: unknown dataset layout - trial files must sit in "
                                  f"ROOT/<subject>/<trial>/, found them {len(rel.parts)} folder(s) deep; {layout}")
        if not fnmatch.fnmatch(d.name, trial_glob):
            continue
        m = GT_SPEED_RE.search(d.name)
        speed = float(f"{m.group(1)}.{m.group(2)}") if m else None
        if speed is None or not any(abs(speed - s) < 1e-6 for s in speeds_m_s):
            skipped.append(f"{rel}: speed {speed if speed is not None else 'not in the name'} not analysed")
            continue
        trials.append(dict(subject=d.parent.name, trial=d.name, speed_m_s=speed, folder=d))
    if not trials:
        raise EvaluationError(f"{root}: no trial folder matches {trial_glob!r} with a speed in "
                              f"{list(speeds_m_s)} m/s ({len(trial_dirs)} trial folder(s) found, e.g. "
                              f"{[d.name for d in trial_dirs[:5]]}); {layout}")
    return trials, skipped


def _clean_gaps(t: np.ndarray, x: np.ndarray, path: Path, column: str) -> np.ndarray:
    """Interior NaN runs up to GT_MAX_GAP_S are interpolated; NaN at the ends is left for trimming."""
    good = np.isfinite(x)
    if not np.any(good):
        raise EvaluationError(f"{path}: column {column!r} has no numeric values")
    i0, i1 = np.flatnonzero(good)[[0, -1]]
    inner = ~good[i0:i1 + 1]
    for a, b in contiguous_runs(inner):
        gap_s = t[i0 + b] - t[i0 + a - 1]
        if gap_s > GT_MAX_GAP_S:
            raise EvaluationError(f"{path}: column {column!r} has a {gap_s:.2f} s gap of missing values at "
                                  f"t = {t[i0 + a]:.2f} s (up to {GT_MAX_GAP_S} s is interpolated)")
    if np.any(inner):
        x = x.copy()
        x[i0:i1 + 1] = np.interp(t[i0:i1 + 1], t[i0:i1 + 1][~inner], x[i0:i1 + 1][~inner])
    return x


def load_gt_trial(trial: dict, moment_sign: int = 1) -> dict[str, Any]:
    """Read one trial's hip angle/velocity/moment and resample them to the 50 Hz control rate.

    Returns ``t_s`` (s, from 0), ``q_r q_l`` (rad), ``dq_r dq_l`` (rad/s), ``m_r m_l`` (N m/kg, flexion +)
    on a common uniform grid at 1 / CONTROL_DT_S over the span all three files cover, and the files used.
    """
    d, subject = Path(trial["folder"]), trial["subject"]
    sig: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    files: dict[str, str] = {}
    for kind, (stem, columns) in GT_FILES.items():
        path = _find_gt_file(d, subject, stem)
        if path is None and kind == "moment":
            path = _find_gt_file(d, subject, GT_MOMENT_FALLBACK)
        if path is None:
            alt = f", or {GT_MOMENT_FALLBACK}.csv for a trial without an exo" if kind == "moment" else ""
            raise EvaluationError(f"{d}: missing the {stem!r} file ({stem}.csv or "
                                  f"{subject}_{d.name}_{stem}.csv{alt})")
        files[kind] = str(path)
        cols = read_csv_columns(path, columns, what=f"the dataset's {stem} file")
        t = cols.pop("time")
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise EvaluationError(f"{path}: column 'time' must be finite and strictly increasing (s)")
        for key, x in cols.items():
            sig[key] = (t, _clean_gaps(t, x, path, columns[key]))
    t0 = max(float(t[np.isfinite(x)][0]) for t, x in sig.values())
    t1 = min(float(t[np.isfinite(x)][-1]) for t, x in sig.values())
    if t1 - t0 < 2 * CONTROL_DT_S:
        raise EvaluationError(f"{d}: the angle, velocity and moment files share no common time span")
    grid = t0 + CONTROL_DT_S * np.arange(int(math.floor((t1 - t0) / CONTROL_DT_S + 1e-9)) + 1)
    # the dataset's signals are already low-pass filtered (angle_filt, moment_filt), so plain linear
    # interpolation to 50 Hz does not alias
    res = {k: np.interp(grid, t[np.isfinite(x)], x[np.isfinite(x)]) for k, (t, x) in sig.items()}
    out = dict(t_s=grid - t0, files=files)
    for side in ("r", "l"):
        out[f"q_{side}"] = np.radians(res[f"q_{side}"])
        out[f"dq_{side}"] = np.radians(res[f"dq_{side}"])
        out[f"m_{side}"] = moment_sign * res[f"m_{side}"]
    return out


def analyse_gt_trial(trial: dict, policy: Callable[[np.ndarray], np.ndarray], args: Any) -> dict[str, Any]:
    """One trial: policy torque û × limit, power τ·q̇, cycles at peak flexion, peaks and lag (both legs)."""
    data = load_gt_trial(trial, args.moment_sign)
    fs = 1.0 / CONTROL_DT_S
    u = run_exo_policy(policy, data["q_r"], data["q_l"], data["dq_r"], data["dq_l"])
    out: dict[str, Any] = dict(subject=trial["subject"], trial=trial["trial"], speed_m_s=trial["speed_m_s"],
                               folder=str(trial["folder"]), files=data["files"], duration_s=float(data["t_s"][-1]))
    for j, side in enumerate(("r", "l")):
        leg = "right" if side == "r" else "left"
        tau = u[:, j] * args.limit
        dq, q, moment = data[f"dq_{side}"], data[f"q_{side}"], data[f"m_{side}"]
        cycles = segment_cycles(q, fs, min_cycle_s=args.min_cycle_s, max_cycle_s=args.max_cycle_s)
        require_cycles(cycles, args.min_cycles, data["files"]["angle"], f" on the {leg} hip")
        per = cycle_metrics(tau, dq, cycles)
        cycle_s = float(np.mean([b - a for a, b in cycles])) / fs
        a0, b0 = cycles[0][0], cycles[-1][1]
        # lag over the segmented span; a lag is defined modulo the cycle, so search +- half a cycle
        lag_s = math.nan  # undefined for a constant torque (e.g. a policy saturated all the time)
        if np.ptp(tau[a0:b0]) > 0 and np.ptp(moment[a0:b0]) > 0:
            lag_s = phase_lag(moment[a0:b0], tau[a0:b0], fs, max_lag_s=0.5 * cycle_s)
        out[leg] = dict(
            n_cycles=len(cycles), cycle_s=cycle_s,
            peak_torque_nm=float(per["tau_max"].mean()), peak_power_w=float(per["peak_power_w"].mean()),
            tau_rms=float(per["tau_rms"].mean()), mpp=float(per["mpp"].mean()), mnp=float(per["mnp"].mean()),
            lag_s=lag_s, lag_pct=100.0 * lag_s / cycle_s,
            curves=dict(torque_nm=normalize_cycles(tau, cycles), moment_bio=normalize_cycles(moment, cycles),
                        power_w=normalize_cycles(tau * dq, cycles),
                        hip_angle_deg=normalize_cycles(np.degrees(q), cycles)),
        )
    return out


DATASET_METRICS = ("peak_torque_nm", "peak_power_w", "lag_s", "lag_pct", "tau_rms", "mpp", "mnp", "cycle_s")


def analyse_dataset(args: Any) -> dict[str, Any]:
    """The whole dataset -> JSON-ready result: per trial, per speed (mean/SD/range over subjects), profiles."""
    trials, skipped = discover_gt_trials(args.root, args.trial_glob, args.speeds_m_s)
    try:
        if args.policy.suffix == ".pt":
            import smat.export  # a stage checkpoint: the training side reads it (torch), an .npz needs NumPy only
            policy = smat.export.exo_policy_from_checkpoint(args.policy)
        else:
            policy = ExoPolicy.load(args.policy)
    except (OSError, ValueError, KeyError, ImportError) as exc:
        raise EvaluationError(f"{args.policy}: cannot load the exo policy ({exc})") from exc
    results, failed = [], []
    for i, tr in enumerate(trials, start=1):
        print(f"dataset: [{i}/{len(trials)}] {tr['subject']} {tr['trial']} ({tr['speed_m_s']:g} m/s)", flush=True)
        try:
            results.append(analyse_gt_trial(tr, policy, args))
        except EvaluationError as exc:
            if not args.skip_bad_trials:
                raise
            failed.append(str(exc))
            print(f"skipped: {exc}", file=sys.stderr)
    if not results:
        raise EvaluationError(f"{args.root}: every trial failed: {failed[:3]}")
    speeds: dict[str, dict] = {}
    for speed in sorted({r["speed_m_s"] for r in results}):
        rs = [r for r in results if r["speed_m_s"] == speed]
        subs = sorted({r["subject"] for r in rs}, key=natural_key)
        rec: dict[str, Any] = dict(speed_m_s=speed, subjects=subs, n_subjects=len(subs), n_trials=len(rs))
        for leg in ("right", "left"):
            # average trials within a subject first, so every subject weighs the same
            per_sub = {s: {m: finite_mean([r[leg][m] for r in rs if r["subject"] == s]) for m in DATASET_METRICS}
                       for s in subs}
            rec[leg] = {m: stats([per_sub[s][m] for s in subs]) for m in DATASET_METRICS}
            rec[leg]["per_subject"] = per_sub
            rec[leg]["n_cycles"] = int(sum(r[leg]["n_cycles"] for r in rs))
            sub_curves = [{k: np.concatenate([r[leg]["curves"][k] for r in rs if r["subject"] == s])
                           for k in rs[0][leg]["curves"]} for s in subs]
            prof = group_profiles(sub_curves, ["torque_nm", "moment_bio", "power_w", "hip_angle_deg"])
            peak_bio = float(np.max(np.abs(prof["moment_bio"]["mean"])))
            peak_exo = float(np.max(np.abs(prof["torque_nm"]["mean"])))
            prof["moment_bio_scale"] = peak_exo / peak_bio if peak_bio > 0 else 0.0  # for the figure only
            rec[f"profiles_{leg}"] = prof
        speeds[f"{speed:g}"] = rec
    per_trial = [{k: v for k, v in r.items() if k not in ("right", "left")}
                 | {leg: {k: v for k, v in r[leg].items() if k != "curves"} for leg in ("right", "left")}
                 for r in results]
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(args).items()}
    return dict(job="dataset", settings=settings,
                policy=dict(path=str(args.policy), stage=policy.stage, source=policy.source),
                obs_layout=list(EXO_OBS_LAYOUT), files=GT_FILES, trials=per_trial, speeds=speeds,
                skipped=skipped, failed=failed, paper=PAPER_OPEN_DATA)


def dataset_markdown(result: dict[str, Any], side: str = "r") -> str:
    """Per-speed table: ours (mean ± SD, [min–max] over subjects) beside the paper's ranges."""
    leg = "right" if side == "r" else "left"
    lim = result["settings"]["limit"]
    p = PAPER_OPEN_DATA

    def cell(s: dict, scale: float = 1.0, nd: int = 1) -> str:
        if s["mean"] is None:
            return "—"
        sd = s["sd"] * scale if s["sd"] is not None else None
        lo, hi = fmt_num(s["min"] * scale, nd), fmt_num(s["max"] * scale, nd)
        return f"{fmt_mean_sd(s['mean'] * scale, sd, nd)} [{lo}–{hi}]"

    headers = ["Speed (m/s)", "subjects", "trials", "cycles", "peak torque (N·m)", "paper", "peak power (W)",
               "paper", "lag (ms)", "paper", "lag (% cycle)", "paper"]
    rows = []
    for rec in result["speeds"].values():
        g = rec[leg]
        rows.append([f"{rec['speed_m_s']:g}", rec["n_subjects"], rec["n_trials"], g["n_cycles"],
                     cell(g["peak_torque_nm"]), fmt_range(p["peak_torque_nm"]), cell(g["peak_power_w"]),
                     fmt_range(p["peak_power_w"], 0), cell(g["lag_s"], 1000.0, 0), f"~{fmt_range(p['lag_ms'], 0)}",
                     cell(g["lag_pct"]), fmt_range(p["lag_pct"], 0)])
    md = [f"# Open-data validation: exo policy on measured gait ({leg} leg; paper Fig. 6)\n\n",
          f"Policy `{Path(result['policy']['path']).name}` at a {lim:g} N·m limit; hip angles/velocities resampled "
          "to 50 Hz and fed tick by tick through ExoObsHistory; cycles from peak hip flexion; per trial the "
          "cycle means of peak |τ| and peak τ·q̇, and the lag of the exo torque behind the biological hip "
          "moment by cross-correlation (positive = exo later). Ours: mean ± SD [min–max] over subjects. "
          f"Paper: ranges over the three speeds at a {p['limit_nm']:g} N·m limit.\n\n",
          markdown_table(headers, rows)]
    if abs(lim - p["limit_nm"]) > 1e-9:
        md.append(f"\nNote: the paper's torque and power were at {p['limit_nm']:g} N·m, these at {lim:g} N·m.\n")
    if result["skipped"]:
        md.append(f"\n{len(result['skipped'])} matching trial folder(s) had no requested speed in the name "
                  "(see `skipped` in the JSON).\n")
    if result["failed"]:
        md.append("\n**Failed trials (skipped)**\n\n" + "".join(f"- {f}\n" for f in result["failed"]))
    return "".join(md)


def dataset_figure(result: dict[str, Any], side: str = "r") -> Figure:
    """Fig. 6: per speed, cycle-normalised mean exo torque (solid) vs biological moment scaled to the exo
    peak (dashed); exo power (thin: subjects, bold: mean)."""
    leg = "right" if side == "r" else "left"
    fig, axes = new_figure(2, 1, FIG6_SIZE_IN, title=(
        f"Open-data validation ({leg} hip, limit {result['settings']['limit']:g} N·m): exo torque vs biological "
        "hip moment\n(dashed, scaled to the exo peak) and exo power per walking speed"))
    ax_t, ax_p = axes[0, 0], axes[1, 0]
    for i, rec in enumerate(result["speeds"].values()):
        color = table_color(SPEED_COLORS, rec["speed_m_s"], i)
        prof = rec[f"profiles_{leg}"]
        pct = np.asarray(prof["gait_cycle_pct"])
        lag = rec[leg]["lag_pct"]["mean"]
        lag_txt = f", lag {lag:.0f} %" if lag is not None else ""
        plot_mean_band(ax_t, pct, np.asarray(prof["torque_nm"]["mean"]), np.asarray(prof["torque_nm"]["sd"]), color,
                       f"{rec['speed_m_s']:g} m/s exo (n = {rec['n_subjects']}{lag_txt})")
        ax_t.plot(pct, prof["moment_bio_scale"] * np.asarray(prof["moment_bio"]["mean"]), color=color,
                  linestyle="--", linewidth=1.5, label=f"{rec['speed_m_s']:g} m/s biological (scaled)")
        for curve in prof["power_w"]["subjects"]:
            ax_p.plot(pct, curve, color=color, linewidth=0.6, alpha=0.5)
        ax_p.plot(pct, prof["power_w"]["mean"], color=color, linewidth=2.2, label=f"{rec['speed_m_s']:g} m/s")
    style_cycle_axis(ax_t, "Hip torque (N·m)",
                     "Exo torque (solid) and biological hip moment (dashed, scaled), flexion +")
    style_cycle_axis(ax_p, "Exo power (W)", "Exo power τ·q̇ (thin: subject means, bold: group mean)", xlabel=True)
    ax_t.legend(fontsize=7, loc="best", ncol=2)
    ax_p.legend(fontsize=8, loc="best")
    return fig
