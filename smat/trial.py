"""The ``trial`` analysis of ``evaluate.py``: deployment logs (the CSV ``deploy_exo.py`` writes, 50 Hz) -> per
subject and assistance condition tau_RMS, tau_MAX, MPP, MNP (paper Table IV) and the group-mean hip angle, exo
torque and power over the gait cycle (paper Fig. 7).

``discover_logs`` finds the logs (``LOGS/<subject>/<limit>Nm.csv`` or ``SUBJECT:LIMIT_NM:PATH``), ``analyse_log``
reads one (only ticks in ``LOG_ACTIVE_STATES``; the log split at gaps; the velocity filtered by
``filter_velocity``; cycles at peak hip flexion), ``analyse_trials`` pools them, ``trial_markdown`` and
``trial_figure`` are the table and Fig. 7. Logs of a dry run (their ``source`` column) are labelled as such in
every output and never set beside the paper's numbers. The functions taking ``args`` read the ``trial`` job's
options, ``evaluate.TrialArgs`` (a dataclass: ``analyse_trials`` records its fields). NumPy and SciPy only.
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np
from matplotlib.figure import Figure

from exo_device.contract import CONTROL_DT_S
from smat.gait_analysis import (
    VELOCITY_FILTERS, ZERO_PHASE_ORDER, EvaluationError, apply_velocity_filter, contiguous_runs, cycle_metrics,
    group_profiles, normalize_cycles, pooled_cycle_summary, require_cycles, segment_cycles, stats,
)
from smat.report import (
    CONDITION_COLORS, FIG7_SIZE_IN, fmt_mean_sd, fmt_num, fmt_range, markdown_table, natural_key, new_figure,
    plot_mean_band, read_csv_columns, style_cycle_axis, table_color,
)

# ==================================================================================================
# The paper's numbers (for the side-by-side tables)
# ==================================================================================================
# Table IV: right leg, per subject and mean (+- SD over subjects), 10 and 15 N m torque limits.
PAPER_TABLE_IV: dict[float, dict[str, dict[str, float]]] = {
    10.0: {
        "S1": dict(tau_rms=6.12, tau_max=8.12, mpp=14.93, mnp=-0.16),
        "S2": dict(tau_rms=6.13, tau_max=8.14, mpp=17.26, mnp=-0.11),
        "S3": dict(tau_rms=5.87, tau_max=8.07, mpp=11.74, mnp=-0.15),
        "S4": dict(tau_rms=5.89, tau_max=7.95, mpp=12.90, mnp=-0.09),
        "S5": dict(tau_rms=5.97, tau_max=8.02, mpp=11.27, mnp=-0.10),
    },
    15.0: {
        "S1": dict(tau_rms=9.40, tau_max=12.25, mpp=26.58, mnp=-0.14),
        "S2": dict(tau_rms=9.67, tau_max=12.13, mpp=29.91, mnp=-0.10),
        "S3": dict(tau_rms=9.07, tau_max=12.39, mpp=20.02, mnp=-0.18),
        "S4": dict(tau_rms=9.13, tau_max=12.03, mpp=22.01, mnp=-0.18),
        "S5": dict(tau_rms=9.14, tau_max=12.30, mpp=20.51, mnp=-0.10),
    },
}
PAPER_TABLE_IV_MEAN: dict[float, dict[str, tuple[float, float]]] = {
    10.0: dict(tau_rms=(6.0, 0.1), tau_max=(8.1, 0.1), mpp=(13.6, 2.5), mnp=(-0.1, 0.0)),
    15.0: dict(tau_rms=(9.3, 0.3), tau_max=(12.2, 0.1), mpp=(23.8, 4.3), mnp=(-0.1, 0.0)),
}
# Lim et al. 2019, delayed output feedback control, treadmill 4 km/h (as quoted in the paper's Results).
LIM2019_DOFC = dict(mpp_w=(9.9, 11.6), tau_rms_nm=6.0)

TRIAL_METRICS = ("tau_rms", "tau_max", "mpp", "mnp")
METRIC_LABELS = dict(tau_rms="τ_RMS (N·m)", tau_max="τ_MAX (N·m)", mpp="MPP (W)", mnp="MNP (W)")

# ==================================================================================================
# Input formats
# ==================================================================================================
# Deployment log (deploy_exo.py): the one place naming the columns `trial` reads. Keys are used in this
# file; values are the CSV header names. Only ticks whose `state` is in LOG_ACTIVE_STATES count.
LOG_COLUMNS: dict[str, str] = {
    "t_s": "t_s",  # tick time (s)
    "q_r": "q_r_rad",  # right hip flexion angle (rad, flexion positive)
    "q_l": "q_l_rad",
    "dq_r": "dq_r_rad_s",  # right hip flexion velocity (rad/s), unfiltered
    "dq_l": "dq_l_rad_s",
    "tau_r": "tau_r_nm",  # commanded right hip torque after the safety pipeline (N m, flexion positive)
    "tau_l": "tau_l_nm",
    "state": "state",  # controller state; text
}
# deploy_exo.LoopState: only full-gain ticks count (not the soft-start ramp, the fade-out, faults).
LOG_ACTIVE_STATES: frozenset[str] = frozenset({"assist"})
# Where a log's numbers come from (deploy_exo.LOG_SOURCES, in every row): "device" or "dry-run", a rehearsal on
# simulated motors moved by a scripted wearer, which `trial` labels as such everywhere and never sets beside
# the paper's Table IV. Logs written before deploy_exo.py recorded it have no such column.
LOG_SOURCE_COLUMN = "source"
LOG_SOURCE_DRY_RUN = "dry-run"
LOG_SOURCE_UNRECORDED = "not recorded"
DRY_RUN_LABEL = "dry run (simulated motors, scripted wearer)"
LOG_RATE_HZ = 1.0 / CONTROL_DT_S  # 50 Hz
LOG_GAP_PERIODS = 3.0  # a tick more than 3 periods after the previous one breaks the log (>= 2 ticks lost)
# `--logs-dir` file names: <limit>Nm[_anything].csv, e.g. 10Nm.csv, 7.5Nm.csv, 15Nm_part2.csv
LOG_NAME_RE = re.compile(r"^(?P<limit>\d+(?:\.\d+)?)\s*nm(?:[_\-. ].*)?$", re.IGNORECASE)


def _limit_key(limit_nm: float) -> str:
    return f"{limit_nm:g}"


def filter_velocity(dq: np.ndarray, fs_hz: float, args: Any) -> np.ndarray:
    """The logged hip velocity filtered as ``args.velocity_filter`` says (see ``VELOCITY_FILTERS``)."""
    return apply_velocity_filter(dq, fs_hz, args.velocity_filter, zero_phase_cutoff_hz=args.zero_phase_cutoff_hz,
                                 one_euro_min_cutoff_hz=args.one_euro_min_cutoff_hz, one_euro_beta=args.one_euro_beta,
                                 one_euro_d_cutoff_hz=args.one_euro_d_cutoff_hz)


def velocity_filter_text(settings: Mapping[str, Any]) -> str:
    """One sentence naming the velocity filter (and its settings) ``trial`` used, for tables and captions."""
    method = settings["velocity_filter"]
    if method == "zero-phase":
        return (f"zero-phase: {ZERO_PHASE_ORDER}nd-order Butterworth low-pass "
                f"at {settings['zero_phase_cutoff_hz']:g} Hz run forward and backward (no lag)")
    euro = (f"min cutoff {settings['one_euro_min_cutoff_hz']:g} Hz, beta {settings['one_euro_beta']:g}, "
            f"d cutoff {settings['one_euro_d_cutoff_hz']:g} Hz")
    if method == "one-euro-zero-phase":
        return f"One Euro filter run forward and backward (no net lag; {euro})"
    if method == "one-euro":
        return f"causal One Euro filter, as online ({euro}; its lag lowers MPP and inflates MNP)"
    return "none (the logged velocity as it is)"


def check_trial_args(args: Any) -> None:
    if args.velocity_filter not in VELOCITY_FILTERS:
        raise EvaluationError(f"--velocity-filter {args.velocity_filter!r}: "
                              f"choose one of {', '.join(VELOCITY_FILTERS)}")
    nyquist = 0.5 * LOG_RATE_HZ
    if not (math.isfinite(args.zero_phase_cutoff_hz) and 0 < args.zero_phase_cutoff_hz < nyquist):
        raise EvaluationError(f"--zero-phase-cutoff-hz {args.zero_phase_cutoff_hz}: must lie between 0 and "
                              f"{nyquist:g} Hz (half the {LOG_RATE_HZ:g} Hz log rate)")
    if not (args.one_euro_min_cutoff_hz > 0 and args.one_euro_d_cutoff_hz > 0 and args.one_euro_beta >= 0):
        raise EvaluationError("--one-euro-min-cutoff-hz and --one-euro-d-cutoff-hz must be > 0, --one-euro-beta >= 0")
    if args.min_cycles < 1:
        raise EvaluationError(f"--min-cycles {args.min_cycles}: must be at least 1")
    if not (0 < args.min_cycle_s < args.max_cycle_s):
        raise EvaluationError(f"--min-cycle-s {args.min_cycle_s} / --max-cycle-s {args.max_cycle_s}: need "
                              "0 < min < max (s)")


def _parse_limit(text: str, source: str) -> float:
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*(?:nm)?\s*", text, flags=re.IGNORECASE)
    if not m:
        raise EvaluationError(f"{source}: cannot read a torque limit (N·m) from {text!r}; write e.g. 10 or 10Nm")
    return float(m.group(1))


def discover_logs(logs_dir: Optional[Path], log_specs: Sequence[str]) -> list[tuple[str, float, Path]]:
    """(subject, limit N m, path) for every deployment log; EvaluationError on an unknown layout."""
    expected = "expected LOGS/<subject>/<limit>Nm.csv, e.g. LOGS/S1/10Nm.csv"
    found: list[tuple[str, float, Path]] = []
    if logs_dir is not None:
        root = Path(logs_dir)
        if not root.is_dir():
            raise EvaluationError(f"{root}: logs folder not found")
        for p in sorted(root.iterdir()):
            if p.is_file() and p.suffix.lower() == ".csv":
                raise EvaluationError(f"{p}: unknown log layout - a log sits directly in the logs folder; "
                                      f"{expected} (one folder per subject), or pass --log SUBJECT:LIMIT:PATH")
            if not p.is_dir():
                continue
            for f in sorted(p.iterdir()):
                if not (f.is_file() and f.suffix.lower() == ".csv"):
                    continue
                m = LOG_NAME_RE.match(f.stem)
                if not m:
                    raise EvaluationError(f"{f}: unknown log layout - cannot read the condition from the file "
                                          f"name; {expected} (0Nm.csv, 10Nm.csv, 15Nm.csv, 10Nm_part2.csv)")
                found.append((p.name, float(m.group("limit")), f))
        if not found:
            raise EvaluationError(f"{root}: no deployment logs found; {expected}")
    for spec in log_specs:
        parts = spec.split(":", 2)
        if len(parts) != 3 or not parts[0].strip() or not parts[2].strip():
            raise EvaluationError(f"--log {spec!r}: expected SUBJECT:LIMIT_NM:PATH, e.g. S1:10:logs/s1_10.csv")
        found.append((parts[0].strip(), _parse_limit(parts[1], f"--log {spec!r}"), Path(parts[2].strip())))
    if not found:
        raise EvaluationError("no deployment logs given: pass --logs-dir LOGS (LOGS/<subject>/<limit>Nm.csv) "
                              "or --log SUBJECT:LIMIT_NM:PATH")
    seen = set()
    for _, _, path in found:
        if path.resolve() in seen:
            raise EvaluationError(f"{path}: the same log is given twice")
        seen.add(path.resolve())
    return found


def analyse_log(path: Path, limit_nm: float, args: Any) -> dict[str, Any]:
    """One deployment log -> per leg: per-cycle metrics and gait-cycle curves, plus file facts.

    Only ticks whose ``state`` is active and whose numbers are finite count; the log is split at any
    other tick and at missed ticks (gaps > ``LOG_GAP_PERIODS`` nominal periods: a late tick of a soft
    real-time loop is not a gap, a lost stretch is), the velocity is filtered (``filter_velocity``) within
    each contiguous run (the filter restarts after a gap) and cycles never span a break.
    """
    path = Path(path)
    cols = read_csv_columns(path, {**LOG_COLUMNS, "source": LOG_SOURCE_COLUMN}, text={"state", "source"},
                            what="a deploy_exo.py log", optional={"source"})
    sources = sorted({str(v).strip() for v in cols.pop("source", [])} - {""})
    if len(sources) > 1:
        raise EvaluationError(f"{path}: column {LOG_SOURCE_COLUMN!r} names more than one source "
                              f"({', '.join(sources)}): one log is one run, on the device or a dry run")
    source = sources[0] if sources else LOG_SOURCE_UNRECORDED
    t = cols["t_s"]
    n = t.size
    state = np.array([str(s).strip().lower() for s in cols["state"]])
    active = np.isin(state, list(LOG_ACTIVE_STATES))
    if not np.any(active):
        raise EvaluationError(f"{path}: no ticks in state {sorted(LOG_ACTIVE_STATES)} (column "
                              f"{LOG_COLUMNS['state']!r}; found {sorted(set(state.tolist()))[:8]})")
    numeric = np.stack([cols[k] for k in LOG_COLUMNS if k != "state"], axis=1)
    ok = active & np.all(np.isfinite(numeric), axis=1)
    dt = np.diff(t)
    if np.any(np.isfinite(dt) & (dt <= 0)):
        i = int(np.flatnonzero(dt <= 0)[0]) + 1
        raise EvaluationError(f"{path}: column {LOG_COLUMNS['t_s']!r} is not increasing at data row {i + 1}")
    pair_ok = ok[1:] & ok[:-1]
    if not np.any(pair_ok):
        raise EvaluationError(f"{path}: fewer than two consecutive valid ticks")
    dt_nom = float(np.median(dt[pair_ok]))
    fs = 1.0 / dt_nom
    brk = np.zeros(n, bool)  # True where tick i does not follow tick i-1 closely
    brk[1:] = ~(dt <= LOG_GAP_PERIODS * dt_nom)
    warnings: list[str] = []
    if abs(fs - LOG_RATE_HZ) > 0.05 * LOG_RATE_HZ:
        warnings.append(f"{path}: tick rate {fs:.1f} Hz, expected {LOG_RATE_HZ:.0f} Hz")
    runs = []
    for a, b in contiguous_runs(ok):
        cuts = [a] + [int(i) for i in np.flatnonzero(brk[a + 1:b]) + a + 1] + [b]
        runs += [(c0, c1) for c0, c1 in zip(cuts[:-1], cuts[1:]) if c1 - c0 >= 3]
    tau_peak = float(np.max(np.abs(np.concatenate([cols["tau_r"][ok], cols["tau_l"][ok]]))))
    if tau_peak > max(1.05 * limit_nm, limit_nm + 0.5):
        warnings.append(f"{path}: commanded torque reaches {tau_peak:.2f} N·m, above this condition's limit "
                        f"{limit_nm:g} N·m - is the file named for the right condition?")
    out: dict[str, Any] = dict(file=str(path), source=source, limit_nm=limit_nm, fs_hz=fs, n_ticks=n,
                               active_s=float(np.sum(ok)) * dt_nom, n_runs=len(runs), warnings=warnings)
    for side in ("r", "l"):
        q, dq, tau = cols[f"q_{side}"], cols[f"dq_{side}"], cols[f"tau_{side}"]
        dq_f = np.full(n, np.nan)
        cycles: list[tuple[int, int]] = []
        for a, b in runs:
            dq_f[a:b] = filter_velocity(dq[a:b], fs, args)
            cycles += [(a + c0, a + c1) for c0, c1 in segment_cycles(
                q[a:b], fs, min_cycle_s=args.min_cycle_s, max_cycle_s=args.max_cycle_s)]
        leg = "right" if side == "r" else "left"
        require_cycles(cycles, args.min_cycles, str(path), f" on the {leg} hip within active ticks")
        power = tau * dq_f
        out[side] = dict(
            per_cycle=cycle_metrics(tau, dq_f, cycles),
            cycle_s=np.array([b - a for a, b in cycles]) / fs,
            curves=dict(hip_angle_deg=normalize_cycles(np.degrees(q), cycles),
                        torque_nm=normalize_cycles(tau, cycles),
                        power_w=normalize_cycles(power, cycles),
                        velocity_rad_s=normalize_cycles(dq_f, cycles)),
        )
    return out


def analyse_trials(entries: Sequence[tuple[str, float, Path]], args: Any) -> dict[str, Any]:
    """All logs -> the JSON-ready result: per subject/condition metrics (both legs), group stats, profiles."""
    by_key: dict[tuple[str, float], list[dict]] = {}
    for i, (subject, limit, path) in enumerate(entries, start=1):
        print(f"trial: [{i}/{len(entries)}] {subject} {limit:g} N·m: {path}", flush=True)
        by_key.setdefault((subject, limit), []).append(analyse_log(path, limit, args))
    every_log = [lg for logs in by_key.values() for lg in logs]
    dry = [lg["file"] for lg in every_log if lg["source"] == LOG_SOURCE_DRY_RUN]
    other = [lg["file"] for lg in every_log if lg["source"] != LOG_SOURCE_DRY_RUN]
    if dry and other:
        raise EvaluationError(f"{dry[0]} is a {DRY_RUN_LABEL} and {other[0]} is not: analyse dry runs and "
                              "hardware trials separately, their numbers must not be pooled")
    subjects: dict[str, dict] = {}
    curves: dict[float, dict[str, dict[str, dict]]] = {}  # limit -> leg -> subject -> curves
    warnings: list[str] = []
    for (subject, limit), logs in sorted(by_key.items(), key=lambda kv: (natural_key(kv[0][0]), kv[0][1])):
        rec: dict[str, Any] = dict(files=[lg["file"] for lg in logs],
                                   fs_hz=float(np.mean([lg["fs_hz"] for lg in logs])),
                                   active_s=float(sum(lg["active_s"] for lg in logs)))
        for lg in logs:
            warnings += lg["warnings"]
        for side, leg in (("r", "right"), ("l", "left")):
            rec[leg] = pooled_cycle_summary([lg[side]["per_cycle"] for lg in logs],
                                            [lg[side]["cycle_s"] for lg in logs])
            merged = {name: np.concatenate([lg[side]["curves"][name] for lg in logs])
                      for name in logs[0][side]["curves"]}
            curves.setdefault(limit, {}).setdefault(leg, {})[subject] = merged
        subjects.setdefault(subject, {})[_limit_key(limit)] = rec
    conditions: dict[str, dict] = {}
    for limit in sorted(curves):
        key = _limit_key(limit)
        names = [s for s in subjects if key in subjects[s]]
        cond: dict[str, Any] = dict(limit_nm=limit, subjects=names, n_subjects=len(names))
        for leg in ("right", "left"):
            cond[leg] = {m: stats([subjects[s][key][leg][m] for s in names]) for m in TRIAL_METRICS}
            cond[leg]["n_cycles"] = int(sum(subjects[s][key][leg]["n_cycles"] for s in names))
            cond[f"profiles_{leg}"] = group_profiles([curves[limit][leg][s] for s in names],
                                                ["hip_angle_deg", "torque_nm", "power_w", "velocity_rad_s"])
        conditions[key] = cond
    # a dry run's numbers come from a scripted wearer: the paper's measurements on people are not set beside them
    paper = None if dry else dict(
        table_iv={_limit_key(k): v for k, v in PAPER_TABLE_IV.items()},
        table_iv_mean={_limit_key(k): v for k, v in PAPER_TABLE_IV_MEAN.items()}, lim2019_dofc=LIM2019_DOFC)
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(args).items()}
    return dict(job="trial", source=LOG_SOURCE_DRY_RUN if dry else "device",
                source_not_recorded=[lg["file"] for lg in every_log if lg["source"] == LOG_SOURCE_UNRECORDED],
                settings=settings, velocity_filter=velocity_filter_text(settings),
                log_columns=LOG_COLUMNS, active_states=sorted(LOG_ACTIVE_STATES),
                subjects=subjects, conditions=conditions, warnings=warnings, paper=paper)


def is_dry_run(result: dict[str, Any]) -> bool:
    return result.get("source") == LOG_SOURCE_DRY_RUN


def trial_markdown(result: dict[str, Any], side: str = "r") -> str:
    """Table IV layout, one table per condition, each metric with the paper's value beside it; for dry-run
    logs the same tables without the paper's columns, labelled as a dry run in the title, every table's heading
    and the summary line."""
    leg = "right" if side == "r" else "left"
    metrics, cfg = TRIAL_METRICS, result["settings"]
    dry = is_dry_run(result)
    method = (f"Velocity filter before P = τ·q̇: **{velocity_filter_text(cfg)}**. "
              "Cycles segmented at peak hip flexion; per cycle τ_RMS, τ_MAX = peak |τ|, "
              "MPP/MNP = (1/n) Σ of positive/negative τ·q̇; averaged over cycles per subject; "
              "group mean ± SD (sample SD) over subjects.")
    if dry:
        headers = ["Subject (scripted)", "cycles"] + [METRIC_LABELS[m] for m in metrics]
        md = [f"# Dry run, not a hardware trial: exo torque and power ({leg} leg)\n\n",
              "**Every log here is a `deploy_exo.py --dry-run`** (its `source` column): two simulated X8-25 motors "
              "moved by a scripted walking hip trajectory, nobody wearing the device. These numbers check the "
              "chain policy → safety pipeline → log → analysis; they are not assistance measured on a person, so "
              "the paper's Table IV and Lim et al. 2019 are not set beside them.\n\n",
              method + "\n"]
    else:
        headers = ["Subject", "cycles"] + [h for m in metrics for h in (METRIC_LABELS[m], "paper")]
        md = [f"# Hardware trials: exo torque and power ({leg} leg; paper Table IV)\n",
              method + " Paper values are the right leg.\n"]
        unrecorded = result.get("source_not_recorded") or []
        if unrecorded:
            md.append(f"\n{len(unrecorded)} log(s) do not record their source (written before deploy_exo.py "
                      "did): taken as logs of the device.\n")
    for key, cond in result["conditions"].items():
        limit = cond["limit_nm"]
        paper_rows = {} if dry else PAPER_TABLE_IV.get(limit, {})
        paper_mean = None if dry else PAPER_TABLE_IV_MEAN.get(limit)
        rows = []
        for s in cond["subjects"]:
            rec = result["subjects"][s][key][leg]
            pr = paper_rows.get(s) if side == "r" else None
            cells = []
            for m in metrics:
                cells += [fmt_num(rec[m])] + ([] if dry else [fmt_num(pr[m]) if pr else "—"])
            rows.append([s, rec["n_cycles"]] + cells)
        g = cond[leg]
        cells = []
        for m in metrics:
            cells += [fmt_mean_sd(g[m]["mean"], g[m]["sd"])] + ([] if dry else [
                fmt_mean_sd(*paper_mean[m], nd=1) if (paper_mean and side == "r") else "—"])
        rows.append(["**Mean ± SD**", g["n_cycles"]] + cells)
        if dry:
            md.append(f"\n## Dry run: {limit:g} N·m torque limit ({cond['n_subjects']} scripted wearer(s), "
                      "simulated motors)\n\n")
        else:
            md.append(f"\n## {limit:g} N·m torque limit ({cond['n_subjects']} subject(s))\n\n")
        md.append(markdown_table(headers, rows))
        if not dry and limit not in PAPER_TABLE_IV:
            md.append(f"\n(The paper's Table IV has no {limit:g} N·m condition.)\n")
    ten = result["conditions"].get("10")
    if dry:
        for key, cond in result["conditions"].items():
            md.append(f"\n**{DRY_RUN_LABEL.capitalize()}, {cond['limit_nm']:g} N·m: MPP "
                      f"{fmt_num(cond[leg]['mpp']['mean'])} W at τ_RMS {fmt_num(cond[leg]['tau_rms']['mean'])} N·m "
                      "- a check of the pipeline, not a hardware result.**\n")
    else:
        md.append(f"\nLim et al. 2019 (delayed output feedback, 4 km/h): MPP {fmt_range(LIM2019_DOFC['mpp_w'])} W "
                  f"at τ_RMS ≈ {LIM2019_DOFC['tau_rms_nm']:g} N·m; the paper: 13.6 W at 6.0 N·m (10 N·m limit).")
        if ten:
            md.append(f" Here (10 N·m): MPP {fmt_num(ten[leg]['mpp']['mean'])} W at τ_RMS "
                      f"{fmt_num(ten[leg]['tau_rms']['mean'])} N·m.")
        md.append("\n")
    if result["warnings"]:
        md.append("\n**Warnings**\n\n" + "".join(f"- {w}\n" for w in result["warnings"]))
    return "".join(md)


def trial_figure(result: dict[str, Any], side: str = "r") -> Figure:
    """Fig. 7: group-mean hip angle, exo torque and power over the cycle per condition, ±1 SD bands."""
    leg = "right" if side == "r" else "left"
    n_sub = len(result["subjects"])
    dry = is_dry_run(result)
    title = (f"{DRY_RUN_LABEL.capitalize()}: not a hardware trial\n{leg} hip angle, exo torque and power over "
             "the gait cycle per torque limit\n(mean ± 1 SD; thin: subject means)" if dry else
             f"Hardware trials, {n_sub} subject(s): {leg} hip angle, exo torque and power\n"
             "over the gait cycle per torque limit (mean ± 1 SD; thin: subject means)")
    fig, axes = new_figure(3, 1, FIG7_SIZE_IN, title=title)
    panels = (("hip_angle_deg", f"{leg.capitalize()} hip angle (deg)", "Hip flexion angle (flexion +)"),
              ("torque_nm", "Exo torque (N·m)", "Commanded exo torque (flexion +)"),
              ("power_w", "Power (W)", f"Assistance power τ·q̇ (q̇ filter: {result['settings']['velocity_filter']})"))
    for i, (key, cond) in enumerate(result["conditions"].items()):
        color = table_color(CONDITION_COLORS, cond["limit_nm"], i)
        prof = cond[f"profiles_{leg}"]
        pct = np.asarray(prof["gait_cycle_pct"])
        for ax, (name, _, _) in zip(axes[:, 0], panels):
            p = prof[name]
            for curve in p["subjects"]:
                ax.plot(pct, curve, color=color, linewidth=0.6, alpha=0.5)
            plot_mean_band(ax, pct, np.asarray(p["mean"]), np.asarray(p["sd"]), color,
                           f"{cond['limit_nm']:g} N·m{' dry run' if dry else ''} (n = {cond['n_subjects']})")
    for j, (ax, (_, ylabel, title)) in enumerate(zip(axes[:, 0], panels)):
        style_cycle_axis(ax, ylabel, title, xlabel=(j == len(panels) - 1))
    axes[0, 0].legend(fontsize=8, loc="best")
    return fig
