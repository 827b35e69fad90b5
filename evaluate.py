"""SMAT evaluation: the paper's analyses (Sec. II-E, III; Table IV; Figs. 2-7), a gait video and learning
curves, as one script with subcommands.

    python evaluate.py sim      --stage1 stage1.pt --stage2 stage2.pt --stage4 stage4.pt --out-dir runs/eval/sim
    python evaluate.py ablation --checkpoint "SMAT=stage4.pt" "Stage 3 only=stage3.pt" --out-dir runs/eval/ablation
    python evaluate.py trial    --logs-dir LOGS --out-dir runs/eval/trial
    python evaluate.py dataset  --root GT2024 --policy stage4.pt --limit 15 --out-dir runs/eval/dataset
    MUJOCO_GL=egl python evaluate.py video --checkpoint stage4.pt --out runs/eval/stage4.mp4
    python evaluate.py curves   runs/stage1_quick__1__* runs/stage1_paper__1__* --labels quick paper --out curves.png

``sim``, ``ablation``, ``trial`` and ``dataset`` write three things into their ``--out-dir`` (atomically:
tmp file + rename): ``<job>_metrics.json`` (all numbers), ``<job>_table.md`` (our numbers beside the
paper's) and PNG figures ``<job>_fig*.png`` like the paper's. ``video`` and ``curves`` write the files
named by ``--out``. Long jobs print their progress. Bad input stops with one line naming the problem
(exit status 2).

Subcommands
-----------
``sim``     stage checkpoints rolled out deterministically in smat_env (falls restart from the reference)
            -> rollouts, Stage 2 -> 4 hip muscle activation change, toe-off, symmetry, peak normalized
            torque, negative-work fraction, Stage 1 -> 2 joint RMSE (Sec. III-A/B) and Figs. 2-4. With too
            few gait cycles (a policy that falls) the cycle measures are "n/a" with the reason, the mean
            speed and the activation change are left out, and the figures show time series broken at resets.
``ablation`` labelled checkpoints side by side (repeated labels averaged over seeds): the measures of
            Fig. 5 and its right-hip torque over the cycle.
``trial``   deployment logs (the CSV ``deploy_exo.py`` writes, 50 Hz) -> per subject and assistance
            condition tau_RMS, tau_MAX, MPP, MNP of the right leg (paper Table IV) and the group-mean hip
            angle / exo torque / power over the gait cycle (paper Fig. 7). The velocity is filtered with no
            lag by default (``--velocity-filter zero-phase``; the causal One Euro filter stays an option,
            see ``VELOCITY_FILTERS`` for what each does to MPP/MNP), cycles are segmented at peak hip
            flexion, only ticks in the ``assist`` state count. Layout, either or both of:
              ``--logs-dir LOGS`` with ``LOGS/<subject>/<limit>Nm.csv`` (e.g. ``LOGS/S1/10Nm.csv``,
              ``LOGS/S1/0Nm.csv``; ``10Nm_part2.csv`` adds cycles to the same condition);
              ``--log S1:10:path/to/log.csv`` (SUBJECT:LIMIT_NM:PATH, repeatable).
            The columns it reads are named once, in ``LOG_COLUMNS``. Logs of a dry run (their ``source``
            column) are reported as a dry run in every output and never set beside the paper's numbers.
``dataset`` a folder in the Georgia Tech 2024 layout (Molinaro et al., Nature 2024; never shipped here)
            -> the exo policy's torque at ``--limit`` N m from each trial's measured hip kinematics, per
            speed: peak torque, peak power and the lag behind the biological hip moment (paper Fig. 6).
            Layout: ``ROOT/<subject>/<trial>/<file>.csv`` (extra folders above ``<subject>`` are fine),
            trial folders like ``normal_walk_1_1-2_on`` (``0-6``/``1-2``/``1-8`` -> 0.6/1.2/1.8 m/s),
            files ``angle_filt.csv``, ``velocity.csv``, ``moment_filt_bio.csv`` or the dataset's own
            ``<subject>_<trial>_angle_filt.csv`` naming; see ``GT_FILES``. The dataset's own velocity
            enters the power and the policy unfiltered, as on the device.
``video``   a checkpoint's deterministic rollout seen from the side, the exo torques drawn over it -> an
            MP4 (H.264, imageio-ffmpeg) and a PNG strip of frames. Offscreen rendering: MUJOCO_GL=egl
            (or osmesa on a machine without GPU/EGL).
``curves``  run folders / progress.csv files of stage runs -> one PNG of their learning curves, the stages
            one after another and runs of one stage overlaid, reward terms as weighted per-step means
            (``smat.learning_curves.plot_runs``), and the first -> last numbers of each run printed.

The analysis library is ``smat/gait_analysis.py`` (NumPy and SciPy, no MuJoCo or torch; every function
documents its units and definition): ``one_euro_filter``, ``one_euro_zero_phase``, ``zero_phase_lowpass``,
``segment_cycles``, ``heel_strike_cycles``, ``normalize_cycles``, ``cycle_mean_sd``, ``torque_power_metrics``,
``phase_lag`` (with its search rule), ``dominant_period_samples``, ``run_exo_policy``, ``stats``; its names
are importable from here as well. This file holds the subcommands on top of it, and for rollouts
``simulate`` and ``sim_summary``.

Adding a subcommand: write a dataclass of options (one docstring per field) and a ``run_<job>(args) ->
dict`` that builds its numbers, a Markdown string and matplotlib Figures, and hands them to
``write_outputs`` (which writes them and prints the table and the ``wrote`` line); then register it in
``SUBCOMMANDS`` at the bottom. Shared helpers: ``write_json``,
``markdown_table``, ``fmt_num``/``fmt_mean_sd``, ``new_figure``, ``plot_mean_band``, ``style_cycle_axis``,
``save_figure``, ``stats``, ``read_csv_columns`` and the gait-cycle tools above.
"""

from __future__ import annotations

import csv
import fnmatch
import math
import os
import re
import sys
import textwrap
import dataclasses
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Any, Callable, Collection, Literal, Mapping, Optional, Sequence

if __name__ == "__main__" and not os.environ.get("DISPLAY"):
    # headless command line: offscreen rendering (video) needs EGL, and mujoco reads this at import
    os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import tyro
# Figures are drawn on the Agg canvas directly (no pyplot): files only, headless, and importing this
# module does not change the backend of the caller (e.g. a notebook).
from matplotlib.figure import Figure

from exo_device.contract import CONTROL_DT_S, EXO_OBS_LAYOUT, ExoPolicy, atomic_write
# The analysis library. Its names stay importable from here (``from evaluate import phase_lag``), those
# this file does not use itself included.
from smat.gait_analysis import (  # noqa: F401
    N_CYCLE_POINTS, ONE_EURO_BETA, ONE_EURO_D_CUTOFF_HZ, ONE_EURO_MIN_CUTOFF_HZ, PERIODIC_MIN_AUTOCORR, SIM_CONTACT_BW,
    SIM_CYCLE_S, VELOCITY_FILTERS, ZERO_PHASE_CUTOFF_HZ, ZERO_PHASE_ORDER, EvaluationError, apply_velocity_filter,
    contiguous_runs, cycle_mean_sd, cycle_metrics, dominant_period_samples, finite_mean, group_profiles,
    heel_strike_cycles, normalize_cycles, one_euro_filter, one_euro_zero_phase, pearson_r, phase_lag,
    pooled_cycle_summary, require_cycles, run_exo_policy, segment_cycles, stats, toe_off_pcts, torque_power_metrics,
    zero_phase_lowpass,
)

# Rollouts of stage checkpoints and their measures (the assistance peaks' one definition included); importable
# from here as before.
from smat.rollouts import (  # noqa: E402, F401
    PEAK_KEYS, SIM_HIP_MUSCLES, SIM_JOINTS, CheckpointPolicy, _joint_rmse, _series, _side_cycles, assistance_peaks,
    cycle_profiles, positive_power_fraction, sim_summary, simulate,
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
# Open-data validation (paper Sec. III-C, Fig. 6): ranges over the three speeds, at a 15 N m limit.
PAPER_OPEN_DATA = dict(limit_nm=15.0, peak_torque_nm=(11.6, 12.3), peak_power_w=(38.0, 67.0),
                       lag_pct=(9.0, 20.0), lag_ms=(156.0, 210.0))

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

# ==================================================================================================
# Output helpers (shared by every subcommand)
# ==================================================================================================
# smat.report holds them; importable from here as before
from smat.report import (  # noqa: E402, F401
    CONDITION_COLORS, CYCLE_XLABEL, FIG6_SIZE_IN, FIG7_SIZE_IN, FIG_DPI, SPEED_COLORS, _jsonable, fmt_mean_sd,
    fmt_num, fmt_range, markdown_table, new_figure, plot_mean_band, print_wrote, save_figure, style_cycle_axis,
    write_json, write_outputs, write_text,
)


def read_csv_columns(path: Path, columns: Mapping[str, str], *, text: Collection[str] = (),
                     what: str = "", optional: Collection[str] = ()) -> dict[str, np.ndarray]:
    """Read the named columns of a CSV file with a header row.

    ``columns`` maps our key -> header name (matched case-insensitively, surrounding spaces ignored);
    keys in ``text`` stay strings, the others become float64 (empty cell -> NaN). Blank lines and lines
    starting with ``#`` are skipped. Missing columns or a non-numeric cell raise EvaluationError naming
    the file, the column and (``what``) what kind of file was expected; keys in ``optional`` may be missing
    (they are then left out of the result).
    """
    path = Path(path)
    if not path.is_file():
        raise EvaluationError(f"{path}: file not found")
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            numbered = [(i, ln) for i, ln in enumerate(f, start=1) if ln.strip() and not ln.lstrip().startswith("#")]
    except (OSError, UnicodeDecodeError) as exc:
        raise EvaluationError(f"{path}: cannot read as a text CSV ({exc})") from exc
    if not numbered:
        raise EvaluationError(f"{path}: empty file (no header row)")
    rows = list(csv.reader(ln for _, ln in numbered))
    header = [h.strip().lower() for h in rows[0]]
    index = {h: i for i, h in enumerate(header)}
    columns = {k: v for k, v in columns.items() if not (k in optional and v.lower() not in index)}
    missing = [name for name in columns.values() if name.lower() not in index]
    if missing:
        kind = f" for {what}" if what else ""
        raise EvaluationError(f"{path}: missing column(s) {', '.join(repr(m) for m in missing)}{kind}; "
                              f"the header has {', '.join(repr(h) for h in rows[0][:20])}"
                              f"{' ...' if len(rows[0]) > 20 else ''}")
    idx = {key: index[name.lower()] for key, name in columns.items()}
    need = max(idx.values()) + 1
    cols: dict[str, list] = {key: [] for key in columns}
    for (lineno, _), row in zip(numbered[1:], rows[1:]):
        if len(row) < need:
            raise EvaluationError(f"{path}, line {lineno}: {len(row)} fields, the header has {len(header)}")
        for key, j in idx.items():
            cell = row[j].strip()
            if key in text:
                cols[key].append(cell)
                continue
            try:
                cols[key].append(float(cell) if cell else math.nan)
            except ValueError:
                raise EvaluationError(f"{path}, line {lineno}: column {columns[key]!r} has a non-numeric "
                                      f"value {cell!r}") from None
    if not rows[1:]:
        raise EvaluationError(f"{path}: no data rows under the header")
    return {k: np.asarray(v, dtype=object if k in text else np.float64) for k, v in cols.items()}


def _natural(name: str) -> list:
    # "S2" sorts before "S10"
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", name)]


def _limit_key(limit_nm: float) -> str:
    return f"{limit_nm:g}"


def _color(table: Mapping[float, str], value: float, i: int) -> str:
    for k, c in table.items():
        if abs(k - value) < 1e-6:
            return c
    return f"C{(i + 3) % 10}"


# ==================================================================================================
# trial: hardware deployment logs -> Table IV and Fig. 7
# ==================================================================================================
@dataclass
class TrialArgs:
    """Hardware-trial metrics from deploy_exo.py logs: tau_RMS, tau_MAX, MPP, MNP per subject and condition
    (paper Table IV) and the gait-cycle profiles of Fig. 7."""

    logs_dir: Optional[Path] = None
    """folder laid out as LOGS/<subject>/<limit>Nm.csv, e.g. LOGS/S1/10Nm.csv, LOGS/S1/0Nm.csv
    (10Nm_part2.csv adds to the same condition)"""
    log: Annotated[list[str], tyro.conf.UseAppendAction] = field(default_factory=list)
    """one log as SUBJECT:LIMIT_NM:PATH, e.g. --log S1:10:logs/s1_10.csv; repeat the flag for more (adds to
    --logs-dir; the same subject and limit twice pools the files)"""
    out_dir: Path = Path("runs/eval/trial")
    """where trial_metrics.json, trial_table.md and trial_fig7.png are written"""
    side: Literal["r", "l"] = "r"
    """leg shown in the table and figure (the paper reports the right leg); the JSON has both"""
    min_cycles: int = 3
    """fewest complete gait cycles a log must contain (per leg) before it is accepted"""
    velocity_filter: Literal["zero-phase", "one-euro-zero-phase", "one-euro", "none"] = "zero-phase"
    """filter of the logged hip velocity before P = tau * dq: zero-phase (Butterworth forward + backward, no
    lag; the default, the analysis is offline), one-euro-zero-phase (the paper's One Euro filter run forward
    and backward), one-euro (causal, to match online processing: its lag biases MPP/MNP), none"""
    zero_phase_cutoff_hz: float = ZERO_PHASE_CUTOFF_HZ
    """zero-phase filter: cutoff (Hz) of the 2nd-order Butterworth run forward and backward"""
    one_euro_min_cutoff_hz: float = ONE_EURO_MIN_CUTOFF_HZ
    """One Euro filter on the hip velocity: minimum cutoff (Hz)"""
    one_euro_beta: float = ONE_EURO_BETA
    """One Euro filter: cutoff increase per rad/s^2 of |acceleration| (Hz s^2/rad)"""
    one_euro_d_cutoff_hz: float = ONE_EURO_D_CUTOFF_HZ
    """One Euro filter: cutoff of the derivative's low-pass (Hz)"""
    min_cycle_s: float = 0.5
    """shortest accepted gait cycle (s)"""
    max_cycle_s: float = 3.0
    """longest accepted gait cycle (s); longer ones (pauses) are dropped"""


def filter_velocity(dq: np.ndarray, fs_hz: float, args: "TrialArgs") -> np.ndarray:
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


def _check_trial_args(args: "TrialArgs") -> None:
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


def analyse_log(path: Path, limit_nm: float, args: TrialArgs) -> dict[str, Any]:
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


def analyse_trials(entries: Sequence[tuple[str, float, Path]], args: TrialArgs) -> dict[str, Any]:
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
    for (subject, limit), logs in sorted(by_key.items(), key=lambda kv: (_natural(kv[0][0]), kv[0][1])):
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


def _is_dry_run(result: dict[str, Any]) -> bool:
    return result.get("source") == LOG_SOURCE_DRY_RUN


def trial_markdown(result: dict[str, Any], side: str = "r") -> str:
    """Table IV layout, one table per condition, each metric with the paper's value beside it; for dry-run
    logs the same tables without the paper's columns, labelled as a dry run in the title, every table's heading
    and the summary line."""
    leg = "right" if side == "r" else "left"
    metrics, cfg = TRIAL_METRICS, result["settings"]
    dry = _is_dry_run(result)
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
    dry = _is_dry_run(result)
    title = (f"{DRY_RUN_LABEL.capitalize()}: not a hardware trial\n{leg} hip angle, exo torque and power over "
             "the gait cycle per torque limit\n(mean ± 1 SD; thin: subject means)" if dry else
             f"Hardware trials, {n_sub} subject(s): {leg} hip angle, exo torque and power\n"
             "over the gait cycle per torque limit (mean ± 1 SD; thin: subject means)")
    fig, axes = new_figure(3, 1, FIG7_SIZE_IN, title=title)
    panels = (("hip_angle_deg", f"{leg.capitalize()} hip angle (deg)", "Hip flexion angle (flexion +)"),
              ("torque_nm", "Exo torque (N·m)", "Commanded exo torque (flexion +)"),
              ("power_w", "Power (W)", f"Assistance power τ·q̇ (q̇ filter: {result['settings']['velocity_filter']})"))
    for i, (key, cond) in enumerate(result["conditions"].items()):
        color = _color(CONDITION_COLORS, cond["limit_nm"], i)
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


def run_trial(args: TrialArgs) -> dict[str, Any]:
    """The `trial` job: discover logs, analyse, write JSON, Markdown and Fig. 7; returns the result."""
    _check_trial_args(args)
    result = analyse_trials(discover_logs(args.logs_dir, args.log), args)
    dry = [f"trial: these logs are a {DRY_RUN_LABEL}: a check of the pipeline, not hardware results"]
    result["outputs"] = write_outputs(args.out_dir, "trial", result, trial_markdown(result, args.side),
                                      {"fig7": trial_figure(result, args.side)}, warnings=result["warnings"],
                                      notes=dry if _is_dry_run(result) else ())
    return result


# ==================================================================================================
# dataset: Georgia Tech 2024 open data -> Fig. 6
# ==================================================================================================
@dataclass
class DatasetArgs:
    """Open-data validation (paper Fig. 6): the exo policy's torque from each trial's measured hip kinematics
    (Georgia Tech 2024 layout), per speed: peak torque, peak power and the lag behind the biological
    hip moment."""

    root: Path
    """dataset folder: ROOT/<subject>/<trial>/angle_filt.csv, velocity.csv, moment_filt_bio.csv (or the
    dataset's <subject>_<trial>_<file>.csv names; extra folders above <subject> are fine)"""
    policy: Path
    """exo policy: an exported .npz (ExoPolicy.save) or a stage checkpoint .pt (needs torch)"""
    limit: float = 15.0
    """torque limit (N·m): exo torque = û × limit (the paper's open-data analysis used 15)"""
    out_dir: Path = Path("runs/eval/dataset")
    """where dataset_metrics.json, dataset_table.md and dataset_fig6.png are written"""
    speeds_m_s: tuple[float, ...] = (0.6, 1.2, 1.8)
    """walking speeds (m/s) to analyse, read from trial folder names (_1-2 -> 1.2 m/s)"""
    trial_glob: str = "normal_walk_*"
    """trial folders to consider (shell pattern), e.g. 'normal_walk_*_off' for unpowered-exo trials"""
    moment_sign: Literal[1, -1] = 1
    """multiplies the dataset's hip moment to make it flexion positive (1: the file stores flexion +)"""
    side: Literal["r", "l"] = "r"
    """leg shown in the table and figure; the JSON has both"""
    min_cycles: int = 3
    """fewest complete gait cycles a trial must contain (per leg)"""
    skip_bad_trials: bool = False
    """report and skip trials that fail to load or analyse, instead of stopping at the first"""
    min_cycle_s: float = 0.5
    """shortest accepted gait cycle (s)"""
    max_cycle_s: float = 3.0
    """longest accepted gait cycle (s)"""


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


def analyse_gt_trial(trial: dict, policy: Callable[[np.ndarray], np.ndarray], args: DatasetArgs) -> dict[str, Any]:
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


def analyse_dataset(args: DatasetArgs) -> dict[str, Any]:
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
        subs = sorted({r["subject"] for r in rs}, key=_natural)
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
        color = _color(SPEED_COLORS, rec["speed_m_s"], i)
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


def run_dataset(args: DatasetArgs) -> dict[str, Any]:
    """The `dataset` job: analyse every trial, write JSON, Markdown and Fig. 6; returns the result."""
    result = analyse_dataset(args)
    result["outputs"] = write_outputs(args.out_dir, "dataset", result, dataset_markdown(result, args.side),
                                      {"fig6": dataset_figure(result, args.side)})
    return result


# ==================================================================================================
# Simulation: stage checkpoints rolled out in smat_env (sim, ablation)
# ==================================================================================================
# The paper's simulation results (Sec. III-A, III-B, Figs. 2-5).
PAPER_SIM = dict(
    hip_activation_change_pct=dict(rectfem=-13.5, iliopsoas=-10.5, hamstrings=-9.7, glutmax=-6.6, mean=-10.1),
    flexion_peak=0.83, flexion_peak_pct=75.0, negative_work_fraction=0.10,
    toe_off_pct=dict(r=(57.8, 1.1), l=(58.5, 0.9)), symmetry_r_min=0.92, rmse_stage1_2_deg_max=3.6,
)
PAPER_ABLATION = {  # Fig. 5 and its text
    "SMAT (Stage 3 + Stage 4)": dict(flexion_peak=0.84, opposing_fraction=0.10),
    "Stage 4 only (no Stage 3)": dict(flexion_peak=0.14, opposing_fraction=0.32),
    "Stage 4 only w/o r_exo(4)": dict(negative_power_fraction=0.40),
    "Stage 3 only": dict(note="saturates at ±1 most of the cycle"),
}
SIM_XLABEL = "Gait cycle (%, 0 = heel strike)"


@dataclass
class SimArgs:
    """Roll stage checkpoints out deterministically in smat_env: paper Sec. III-A/B, Figs. 2-4."""

    stage2: Optional[Path] = None
    """Stage 2 checkpoint (the human with the passive exo: the no-assistance baseline)"""
    stage4: Optional[Path] = None
    """Stage 4 checkpoint (co-adapted human and exo at 25 N m)"""
    stage1: Optional[Path] = None
    """Stage 1 checkpoint (unassisted gait; Fig. 2 and the Stage 1 -> 2 joint RMSE)"""
    seconds: float = 20.0
    """simulated seconds per checkpoint (50 Hz); an episode that falls restarts from the reference"""
    seed: int = 0
    """seed of the reference-state initialisations"""
    min_cycles: int = 3
    """gait cycles per leg needed for the cycle-based measures (fewer: reported as not available)"""
    out_dir: Path = Path("runs/eval/sim")
    """folder for sim_metrics.json, sim_table.md and the figures"""


SIM_TIME_WINDOW_S = 4.0  # without enough gait cycles the figures show the first seconds as time series
SIM_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:purple")


def _episode_starts(episode: np.ndarray) -> np.ndarray:
    """Indices where a new episode begins (a reset after a fall)."""
    return np.flatnonzero(np.diff(np.asarray(episode)) != 0) + 1


def _broken_at(x: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Time (s) and ``x`` with a NaN inserted before each reset, so the line breaks there, not jumps."""
    t = np.arange(x.size) * CONTROL_DT_S
    return np.insert(t, starts, np.nan), np.insert(np.asarray(x, dtype=np.float64), starts, np.nan)


def _gait_axes_plot(ax: Any, runs: dict[str, dict], key: str, ylabel: str, title: str, scale: float = 1.0,
                    reference: bool = False) -> None:
    """Right (solid) and left (dashed) mean ± SD over the gait cycle of ``key`` for each run, the reference gait
    (black, ``reference``) over its cycle; or, when a run has too few cycles, both legs' time series of the
    first SIM_TIME_WINDOW_S with the line broken at each reset after a fall (dotted verticals) and the
    reference at the env's phase (thin, the run's colour)."""
    for i, (label, res) in enumerate(runs.items()):
        color = SIM_COLORS[i % len(SIM_COLORS)]
        prof = res["summary"]["profiles"]
        run = res["run"]
        if prof is not None:
            for side, ls in (("r", "-"), ("l", "--")):
                plot_mean_band(ax, prof[side]["pct"], scale * prof[side][f"{key}_mean"],
                               scale * prof[side][f"{key}_sd"], color, f"{label} ({side}, {prof[side]['n']} cycles)",
                               linestyle=ls, linewidth=1.5)
            ax.axvline(prof["r"]["toe_off_pct"], color=color, linestyle=":", linewidth=1)
            ax.set_xlim(0, 100)
            if reference and i == 0 and key in run["reference_cycle"]:
                ax.plot(np.linspace(0, 100, N_CYCLE_POINTS), scale * np.degrees(run["reference_cycle"][key]),
                        color="black", linewidth=1.2, label="reference gait")
            continue
        n = min(len(run["episode"]), int(round(SIM_TIME_WINDOW_S / CONTROL_DT_S)))
        starts = _episode_starts(run["episode"][:n])
        for side, ls in (("r", "-"), ("l", "--")):
            series = _series(run, side)
            if key not in series:
                continue
            t, y = _broken_at(scale * series[key][:n], starts)
            ax.plot(t, y, color=color, linestyle=ls, linewidth=1.3, label=f"{label} ({side})")
            if reference and side == "r" and key in SIM_JOINTS:
                k = SIM_JOINTS.index(key)
                t, y = _broken_at(scale * np.degrees(run["q_ref"][:n, k]), starts)
                ax.plot(t, y, color=color, linewidth=0.8, alpha=0.6, label=f"{label} reference (r)")
        for j, st in enumerate(starts):
            ax.axvline(st * CONTROL_DT_S, color=color, linestyle=":", linewidth=0.8, alpha=0.7,
                       label=f"{label}: reset after a fall" if j == 0 else None)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(True, alpha=0.3)


def _cycle_based(runs: dict[str, dict]) -> bool:
    return all(r["summary"]["profiles"] is not None for r in runs.values())


def _xlabel(ax: Any, runs: dict[str, dict]) -> None:
    shown = min(SIM_TIME_WINDOW_S, max(len(r["run"]["episode"]) for r in runs.values()) * CONTROL_DT_S)
    ax.set_xlabel(SIM_XLABEL if _cycle_based(runs) else
                  f"Time (s), first {shown:g} s — too few complete gait cycles for a cycle average")


SIM_TITLE_WIDTH_CHARS = 70  # a 10 pt title line wider than this is cut at both edges of a 6.4 in figure


def _fig_title(base: str, runs: dict[str, dict], reference: bool = False) -> str:
    """Figure title saying what is drawn: cycle averages or time series, and the line styles; the key to the
    line styles is wrapped to lines that fit the figure's width."""
    if _cycle_based(runs):
        ref = "; black: reference gait" if reference else ""
        head, key = f"{base} over the gait cycle", f"(mean ± SD; right solid, left dashed; dotted: right toe-off{ref})"
    else:
        ref = "; thin: reference at the env's phase" if reference else ""
        head = f"{base}, time series (too few gait cycles)"
        key = f"(right solid, left dashed{ref}; dotted verticals: resets after falls)"
    return head + "\n" + textwrap.fill(key, SIM_TITLE_WIDTH_CHARS)


def _legend_below(fig: Figure, axes: np.ndarray, ncol: int) -> None:
    """One legend for the whole figure, below its panels (the constrained layout makes room for it), so it
    never covers a curve; each label once, from whichever panel drew it; ``ncol`` columns (one per run: the
    entries are filled column by column in the order the runs drew them)."""
    entries: dict[str, Any] = {}
    for ax in axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            entries.setdefault(label, handle)
    if entries:
        fig.legend(list(entries.values()), list(entries), loc="outside lower center",
                   ncol=max(1, min(ncol, len(entries))), fontsize=7)


def sim_figures(runs: dict[str, dict]) -> dict[str, Figure]:
    """Figs. 2-4 of the paper from the rollouts of ``run_sim`` (each run's dict holds ``summary`` and ``run``)."""
    figs = {}
    kin = {k: v for k, v in runs.items() if k in ("Stage 1", "Stage 2")} or runs
    fig, axes = new_figure(3, 1, title=_fig_title("Fig. 2 — joint kinematics", kin, reference=True))
    panels = (("hip_flexion", "Hip flexion (deg)", "(a) hip"),
              ("knee_angle", "Knee angle (deg, flexion < 0)", "(b) knee"),
              ("ankle_angle", "Ankle dorsiflexion (deg)", "(c) ankle"))
    for ax, (j, ylabel, title) in zip(axes[:, 0], panels):
        _gait_axes_plot(ax, kin, j, ylabel, title, reference=True)
    _xlabel(axes[-1, 0], kin)
    _legend_below(fig, axes, len(kin))
    figs["fig2_kinematics"] = fig
    if "Stage 4" in runs:
        s4 = {"Stage 4": runs["Stage 4"]}
        fig, axes = new_figure(3, 1, title=_fig_title("Fig. 3 — Stage 4 hip velocity, exo torque, exo power", s4))
        _gait_axes_plot(axes[0, 0], s4, "dq_hip", "Hip velocity (rad/s)", "(a) hip angular velocity (+ flexion)")
        _gait_axes_plot(axes[1, 0], s4, "u", "Normalized torque û (–)", "(b) normalized exo torque")
        _gait_axes_plot(axes[2, 0], s4, "power", "Exo power (W)", "(c) exo mechanical power τω")
        _xlabel(axes[-1, 0], s4)
        _legend_below(fig, axes, 2)
        figs["fig3_stage4_profiles"] = fig
    act = {k: v for k, v in runs.items() if k in ("Stage 2", "Stage 4")}
    if act:
        fig, axes = new_figure(4, 1, size_in=(6.4, 8.0),
                               title=_fig_title("Fig. 4 — hip muscle activation, Stage 2 vs 4", act))
        for ax, (letter, mus) in zip(axes[:, 0], zip("abcd", SIM_HIP_MUSCLES)):
            _gait_axes_plot(ax, act, mus, "Activation (–)", f"({letter}) {mus}")
        _xlabel(axes[-1, 0], act)
        _legend_below(fig, axes, len(act))
        figs["fig4_hip_muscles"] = fig
    return figs


def sim_verdict(result: dict[str, Any]) -> str:
    """One line saying whether the human walks in the rollouts (at least ``min_cycles`` complete gait cycles per
    leg), with each run's cycles and mean episode: what a training budget bought, before any table."""
    runs, need = result["runs"], result["min_cycles"]

    def facts(label: str) -> str:
        s = runs[label]["summary"]
        return (f"{label} {s['n_cycles']['r']}/{s['n_cycles']['l']} gait cycles r/l, mean episode "
                f"{s['mean_episode_s']:.1f} s, {s['falls']} fall{'' if s['falls'] == 1 else 's'}")

    walking = [k for k in runs if runs[k]["summary"]["walking"]]
    falling = [k for k in runs if k not in walking]
    seconds = f"in {result['seconds']:g} s of simulated time per checkpoint"
    if not falling:
        fell = [k for k in walking if runs[k]["summary"]["falls"]]
        head = ("the human walks in every rollout" if not fell else
                f"the human walks ({need}+ gait cycles per leg) in every run, but {' and '.join(fell)} "
                f"fall{'s' if len(fell) == 1 else ''} too")
        return f"Verdict: {head} ({'; '.join(map(facts, walking))}; {seconds})."
    train = (f"fewer than {need} complete gait cycles per leg: train longer (the paper: ~320 M + 160 M + 1.1 M "
             "+ 66 M steps)")
    if not walking:
        return (f"Verdict: the human does not walk yet at this training budget ({'; '.join(map(facts, falling))}; "
                f"{seconds}): {train}.")
    return (f"Verdict: {' and '.join(walking)} walk{'s' if len(walking) == 1 else ''} "
            f"({'; '.join(map(facts, walking))}); {' and '.join(falling)} not yet "
            f"({'; '.join(map(facts, falling))}; {seconds}): {train}.")


def sim_markdown(result: dict[str, Any]) -> str:
    runs = result["runs"]
    lines = ["# SMAT simulation evaluation\n\n", sim_verdict(result) + "\n\n",
             f"Deterministic rollouts, {result['seconds']:.0f} s of simulated walking per checkpoint "
             f"(falls restart from the reference). Paper values: Sec. III-A/B.\n"]
    rows = []
    for label, r in runs.items():
        s = r["summary"]
        rows.append([label, r["checkpoint"], s["episodes"], s["falls"], fmt_num(s["mean_episode_s"], 1),
                     fmt_num(s["mean_speed_m_s"], 2), f"{s['n_cycles']['r']}/{s['n_cycles']['l']}"])
    lines += ["\n## Rollouts\n\n", markdown_table(["run", "checkpoint", "episodes", "falls", "mean episode (s)",
                                                 "mean speed (m/s)", "gait cycles r/l"], rows)]
    if not all(r["summary"]["walking"] for r in runs.values()):
        lines.append(f"\nMean speed —: fewer than {result['min_cycles']} complete gait cycles per leg, so the "
                     "rollout does not walk; averaged over falls and restarts, the pelvis speed is mostly the "
                     "reference-state start (kept in the JSON as `mean_speed_all_samples_m_s`).\n")
    if "activation_note" in result:
        lines += ["\n## Right hip muscle activation, Stage 2 → Stage 4 (paper Fig. 4)\n\n",
                  result["activation_note"], "\n"]
    if "activation_change_pct" in result:
        ch = result["activation_change_pct"]
        rows = [[m, fmt_num(runs["Stage 2"]["summary"]["hip_activation"][f"{m}_r"], 3),
                 fmt_num(runs["Stage 4"]["summary"]["hip_activation"][f"{m}_r"], 3), fmt_num(ch[m], 1),
                 fmt_num(PAPER_SIM["hip_activation_change_pct"][m], 1)] for m in SIM_HIP_MUSCLES]
        rows.append(["mean of the four", "", "", fmt_num(ch["mean"], 1),
                     fmt_num(PAPER_SIM["hip_activation_change_pct"]["mean"], 1)])
        lines += ["\n## Right hip muscle activation, Stage 2 → Stage 4 (paper Fig. 4)\n\n",
                  markdown_table(["muscle", "Stage 2 mean a", "Stage 4 mean a", "change (%)", "paper (%)"], rows)]
    rows = []
    for label, r in runs.items():
        s = r["summary"]
        toe = lambda side: fmt_mean_sd(s[f"toe_off_pct_{side}"]["mean"], s[f"toe_off_pct_{side}"]["sd"], 1) \
            if s[f"toe_off_pct_{side}"] else "n/a"  # noqa: E731
        sym = s["symmetry_r"]
        defined = [v for v in (sym or {}).values() if v is not None]
        cycles = s["n_cycles"]
        rows.append([label, f"{s['episodes']} / {cycles['r']} + {cycles['l']}", toe("r"), toe("l"),
                     fmt_num(min(defined), 3) if defined else "n/a",
                     fmt_num(s["flexion_peak"], 2), fmt_num(s["flexion_peak_pct"], 0),
                     fmt_num(s["extension_peak"], 2), fmt_num(s["extension_peak_pct"], 0),
                     fmt_num(s["negative_work_fraction"], 2), fmt_num(s["mean_abs_u"], 2)])
    rows.append(["paper", "", "57.8 ± 1.1", "58.5 ± 0.9", "> 0.92", "0.83", "75", "—", "—", "0.10", "—"])
    lines += ["\n## Gait and assistance (paper Sec. III-A/B, Figs. 2-3)\n\n",
              markdown_table(["run", "episodes / cycles r + l", "toe-off r (%)", "toe-off l (%)", "symmetry r (min)",
                              "flexion peak û (cycle mean)", "at (% cycle)", "extension peak û", "at (% cycle)",
                              "negative-work fraction", "mean |û|"], rows),
              "\nPeaks: the signed largest (flexion) and smallest (extension) value of the cycle-mean û over both "
              "legs' cycles, 0 % = heel strike (smat.rollouts.assistance_peaks); the paper's 0.83 at 75 % is the "
              "flexion peak. Negative-work fraction: share of samples (both legs) with exo power τω < 0. "
              "n/a: fewer than the required complete gait cycles per leg. For intervals over many episodes: "
              "`evaluate.py effect`.\n"]
    if "rmse_stage1_2" in result:
        rows = [[k, fmt_num(v["rmse_deg"], 2), fmt_num(v["pearson_r"], 3)] for k, v in result["rmse_stage1_2"].items()]
        lines += ["\n## Stage 1 → Stage 2 joint trajectories (paper: RMSE < 3.6°, r > 0.92)\n\n",
                  markdown_table(["joint", "RMSE (deg)", "Pearson r"], rows)]
    lines += [f"\n{n}\n" for n in result.get("notes", [])]
    return "".join(lines)


def _check_seconds(seconds: float, job: str) -> None:
    if not (math.isfinite(seconds) and seconds >= 1.0):
        raise EvaluationError(f"{job}: --seconds {seconds} must be at least 1 s of simulated time")


def run_sim(args: SimArgs) -> dict[str, Any]:
    _check_seconds(args.seconds, "sim")
    given = {label: p for label, p in (("Stage 1", args.stage1), ("Stage 2", args.stage2), ("Stage 4", args.stage4))
             if p is not None}
    if not given:
        raise EvaluationError("sim: give at least one of --stage1, --stage2, --stage4 (stage checkpoints)")
    runs: dict[str, dict] = {}
    policies = {}
    for label, path in given.items():  # load every checkpoint first: a wrong one fails before any rollout
        policies[label] = CheckpointPolicy(path)
        want = int(label.split()[1])
        if policies[label].stage != want:
            raise EvaluationError(f"{path}: a Stage {policies[label].stage} checkpoint was given as --stage{want}")
    for i, (label, path) in enumerate(given.items(), start=1):
        policy = policies[label]
        print(f"sim: [{i}/{len(given)}] {label} ({path}): {args.seconds:g} s of simulated walking", flush=True)
        run = simulate(policy, policy.stage, args.seconds, args.seed, policy.env_overrides, progress=label)
        runs[label] = {"checkpoint": str(path), "summary": sim_summary(run, args.min_cycles), "run": run}
    result: dict[str, Any] = {"seconds": args.seconds, "seed": args.seed, "runs": runs, "notes": [],
                              "paper": PAPER_SIM}
    result["min_cycles"] = args.min_cycles
    both_walk = all(runs[k]["summary"]["walking"] for k in ("Stage 2", "Stage 4") if k in runs)
    if "Stage 2" in runs and "Stage 4" in runs and not both_walk:
        # a change of mean activations between rollouts that fall within a second compares the first
        # fractions of a second after reference-state starts (activations near 0), not two gaits
        result["activation_note"] = (
            "Not computed: the rollout(s) of " + " and ".join(
                f"{k} ({runs[k]['summary']['n_cycles']['r']}/{runs[k]['summary']['n_cycles']['l']} gait cycles r/l)"
                for k in ("Stage 2", "Stage 4") if not runs[k]["summary"]["walking"])
            + f" have fewer than {args.min_cycles} complete gait cycles per leg. The paper's −10.1 % compares "
            "the activations of two walking gaits; the means of rollouts that fall every fraction of a second "
            "(kept in the JSON as `hip_activation`) do not. Train longer.")
    if "Stage 2" in runs and "Stage 4" in runs and both_walk:
        a2, a4 = runs["Stage 2"]["summary"]["hip_activation"], runs["Stage 4"]["summary"]["hip_activation"]
        ch = {m: 100.0 * (a4[f"{m}_r"] - a2[f"{m}_r"]) / a2[f"{m}_r"] for m in SIM_HIP_MUSCLES}
        ch["mean"] = float(np.mean(list(ch.values())))
        result["activation_change_pct"] = ch
    if "Stage 1" in runs and "Stage 2" in runs:
        p1, p2 = runs["Stage 1"]["summary"]["profiles"], runs["Stage 2"]["summary"]["profiles"]
        if p1 is not None and p2 is not None:
            result["rmse_stage1_2"] = _joint_rmse(p1, p2)
    for label, r in runs.items():
        s = r["summary"]
        if s["profiles"] is None:
            result["notes"].append(
                f"{label}: only {s['n_cycles']['r']}/{s['n_cycles']['l']} complete gait cycles (r/l) in "
                f"{s['seconds']:.0f} s ({s['falls']} falls, mean episode {s['mean_episode_s']:.1f} s); the "
                f"cycle-based measures need {args.min_cycles} per leg: train longer (the paper: ~320 M + 160 M "
                f"+ 1.1 M + 66 M steps).")
    figures = sim_figures(runs)
    result["verdict"] = sim_verdict(result)
    md = sim_markdown(result)
    numbers = {k: v for k, v in result.items() if k != "runs"}  # the JSON: summaries, not the rollouts
    numbers["runs"] = {k: {"checkpoint": v["checkpoint"], "summary": v["summary"]} for k, v in runs.items()}
    result["outputs"] = write_outputs(args.out_dir, "sim", numbers, md, figures, notes=[result["verdict"]])
    return result


@dataclass
class AblationArgs:
    """The ablation measures of the paper's Fig. 5 for checkpoints side by side."""

    checkpoint: list[str] = field(default_factory=list)
    """LABEL=PATH, repeat per checkpoint; repeated labels are averaged (e.g. three seeds), as in Fig. 5"""
    seconds: float = 20.0
    """simulated seconds per checkpoint (50 Hz)"""
    seed: int = 0
    """seed of the reference-state initialisations"""
    min_cycles: int = 3
    """gait cycles per leg needed for the cycle profile (fewer: time-based measures only)"""
    out_dir: Path = Path("runs/eval/ablation")
    """folder for ablation_metrics.json, ablation_table.md and ablation_fig5.png"""


def run_ablation(args: AblationArgs) -> dict[str, Any]:
    _check_seconds(args.seconds, "ablation")
    if not args.checkpoint:
        raise EvaluationError("ablation: give checkpoints as --checkpoint LABEL=PATH (repeat)")
    groups: dict[str, list[Path]] = {}
    for spec in args.checkpoint:
        label, sep, path = spec.partition("=")
        if not sep or not label.strip() or not path.strip():
            raise EvaluationError(f"ablation: {spec!r} is not LABEL=PATH")
        groups.setdefault(label.strip(), []).append(Path(path.strip()))
    result: dict[str, Any] = {"seconds": args.seconds, "conditions": {}, "paper": PAPER_ABLATION}
    fig, axes = new_figure(1, 1, size_in=(6.4, 3.6), title="Fig. 5 — right-hip normalized exo torque per condition")
    ax = axes[0, 0]
    colors = ("tab:blue", "tab:green", "tab:red", "tab:orange", "tab:purple", "tab:brown")
    cycle_plot = False
    n_total, done = sum(len(v) for v in groups.values()), 0
    for i, (label, paths) in enumerate(groups.items()):
        per_run, curves = [], []
        for path in paths:
            policy = CheckpointPolicy(path)
            if policy.exo is None:
                raise EvaluationError(f"{path}: a Stage {policy.stage} checkpoint has no exo policy to ablate")
            done += 1
            print(f"ablation: [{done}/{n_total}] {label} ({path}): {args.seconds:g} s", flush=True)
            run = simulate(policy, policy.stage, args.seconds, args.seed, policy.env_overrides, progress=label)
            summ = sim_summary(run, args.min_cycles)
            prof = summ.pop("profiles")
            if prof is not None:
                curves.append(prof["r"]["u_mean"])
                summ.update({f"{k}_r": v for k, v in assistance_peaks(prof["r"]["pct"], prof["r"]["u_mean"]).items()})
                summ["negative_power_fraction_r"] = prof["r"]["negative_work_fraction"]
            per_run.append(dict(checkpoint=str(path), stage=policy.stage, **summ))
        keys = ("flexion_peak_r", "flexion_peak_pct_r", "extension_peak_r", "max_abs_u", "mean_abs_u",
                "opposing_fraction", "negative_work_fraction")
        cond = {k: stats([r.get(k) for r in per_run]) for k in keys}
        cond["runs"] = per_run
        result["conditions"][label] = cond
        color = colors[i % len(colors)]
        if len(curves) == len(paths):
            cycle_plot = True
            mean, sd = cycle_mean_sd(np.array(curves))
            plot_mean_band(ax, np.linspace(0, 100, N_CYCLE_POINTS), mean, sd, color, f"{label} (n={len(paths)})")
        else:
            n = int(round(SIM_TIME_WINDOW_S / CONTROL_DT_S))
            t, u = _broken_at(run["u"][:n, 0], _episode_starts(run["episode"][:n]))  # broken at resets
            ax.plot(t, u, color=color, label=f"{label} (time series, broken at resets)")
    ax.set_ylabel("Normalized torque û (–)")
    ax.set_xlabel(SIM_XLABEL if cycle_plot else "Time (s) — too few complete gait cycles for a cycle average")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    rows = []
    for label, c in result["conditions"].items():
        g = lambda k: fmt_mean_sd(c[k]["mean"], c[k]["sd"], 2)  # noqa: E731
        cycles = sum(r["n_cycles"]["r"] for r in c["runs"])
        rows.append([label, f"{len(c['runs'])} / {cycles}", g("flexion_peak_r"), g("flexion_peak_pct_r"),
                     g("extension_peak_r"), g("max_abs_u"), g("mean_abs_u"), g("opposing_fraction"),
                     g("negative_work_fraction")])
    for label, p in PAPER_ABLATION.items():
        rows.append([f"paper: {label}", "", fmt_num(p.get("flexion_peak")), "", "", "", "",
                     fmt_num(p.get("opposing_fraction")), fmt_num(p.get("negative_power_fraction"))])
    md = ("# SMAT ablations (paper Fig. 5)\n\n"
          f"Deterministic rollouts, {args.seconds:.0f} s per checkpoint; mean ± SD over the runs of a condition.\n\n"
          + markdown_table(["condition", "runs / right cycles", "flexion peak û r (cycle mean)", "at (% cycle)",
                            "extension peak û r", "max |û|", "mean |û|", "opposing fraction",
                            "negative-power fraction"], rows)
          + "\nOpposing fraction: share of samples with |û| > 0.05 whose torque opposes the hip velocity (ûω < 0). "
            "Negative-power fraction: share of samples with τω < 0. The paper's 0.40 for the run without r_exo(4) "
            "is the fraction of the gait cycle with negative exo power.\n")
    result["outputs"] = write_outputs(args.out_dir, "ablation", result, md, {"fig5": fig})
    return result


# ==================================================================================================
# video: a deterministic rollout seen from the side, exo torques drawn over it
# ==================================================================================================
@dataclass
class VideoArgs:
    """An MP4 and a PNG strip of frames of a checkpoint's deterministic rollout, seen from the side, with the
    exo torques drawn over it (offscreen rendering: set MUJOCO_GL=egl, or osmesa without a GPU)."""

    checkpoint: Path
    """stage checkpoint (.pt) to roll out; Stages 1-2 show zero exo torque"""
    seconds: float = 4.0
    """simulated seconds (falls restart from the reference, marked in the frames)"""
    seed: int = 0
    """seed of the reference-state initialisations"""
    out: Path = Path("runs/eval/video.mp4")
    """MP4 to write (atomically); the strip goes beside it as <name>_strip.png"""
    fps: int = 25
    """frames per second of the video, real time: 50 / fps control steps per frame (50, 25, 10, ... )"""
    width: int = 640
    """frame width (px; rounded down to a multiple of 16 for the H.264 encoder)"""
    height: int = 480
    """frame height (px; rounded down to a multiple of 16)"""
    strip_frames: int = 6
    """frames in the PNG strip, evenly spaced over the rollout"""
    strip_scale: float = 0.5
    """size of each strip frame relative to the video's"""


OVERLAY_COLORS = {"r": (31, 119, 180), "l": (255, 127, 14)}  # tab:blue / tab:orange, as the figures


def _overlay_font(size: int):
    from PIL import ImageFont
    from matplotlib import font_manager

    try:  # DejaVu Sans ships with matplotlib and has Greek letters (τ)
        return ImageFont.truetype(font_manager.findfont("DejaVu Sans"), size)
    except (OSError, ValueError):
        return ImageFont.load_default()


def draw_torque_overlay(frame: np.ndarray, info: Mapping[str, Any], label: str, font=None) -> np.ndarray:
    """``frame`` (h, w, 3 uint8) with the exo torques drawn over it: per hip a bar from the centre line,
    right of it for flexion (+), left for extension, full length = tau_max; the torque in N·m beside it;
    top left the run label, time and episode; with ``info["fell"]`` a note that the episode ended in a fall
    and the state was reset to the reference."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(np.ascontiguousarray(frame))
    draw = ImageDraw.Draw(img, "RGBA")
    h, w = frame.shape[:2]
    font = font or _overlay_font(max(9, h // 32))
    pad, bar_h = max(4, h // 60), max(6, h // 28)
    draw.text((pad, pad), f"{label}   t = {info['t_s']:.2f} s   episode {info['episode'] + 1}", fill=(255, 255, 255),
              font=font)
    if info.get("fell"):
        draw.text((pad, pad + 2 * bar_h), "fell: the episode restarts from the reference",
                  fill=(255, 80, 80), font=font)
    box_top = h - pad - 2 * (bar_h + pad) - pad
    draw.rectangle([0, box_top, w, h], fill=(0, 0, 0, 150))
    cx, half = w // 2, int(0.3 * w)
    tau_max = float(info["tau_max_nm"])
    for k, side in enumerate("rl"):
        y0 = box_top + pad + k * (bar_h + pad)
        tau = round(float(info["tau_nm"][k]), 1) + 0.0  # -0.04 shows as +0.0, not -0.0
        length = int(round(half * (float(info["tau_nm"][k]) / tau_max if tau_max > 0 else 0.0)))
        draw.rectangle([cx - half, y0, cx + half, y0 + bar_h], outline=(160, 160, 160))
        x_a, x_b = sorted((cx, cx + length))
        draw.rectangle([x_a, y0, x_b, y0 + bar_h], fill=OVERLAY_COLORS[side] + (255,))
        name = "right hip" if side == "r" else "left hip"
        draw.text((pad, y0), name, fill=OVERLAY_COLORS[side], font=font)
        draw.text((cx + half + pad, y0), f"τ {tau:+5.1f} N·m", fill=(255, 255, 255), font=font)
    draw.line([cx, box_top + pad // 2, cx, h - pad // 2], fill=(255, 255, 255), width=1)
    draw.text((cx - half, box_top - bar_h - pad), f"← extension   exo torque (full bar = {tau_max:g} N·m)   flexion →",
              fill=(255, 255, 255), font=font)
    return np.asarray(img)


def _tmp_beside(path: Path) -> Path:
    # the encoder picks the container from the extension, so the temporary name keeps it
    return path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")


def run_video(args: VideoArgs) -> dict[str, Any]:
    """The `video` job: roll the checkpoint out, render every (50 / fps)-th step from the side with the torque
    overlay into an MP4 (H.264 via imageio-ffmpeg) and a PNG strip; returns paths and the rollout's facts."""
    _check_seconds(args.seconds, "video")
    control_hz = round(1.0 / CONTROL_DT_S)
    if args.fps < 1 or control_hz % args.fps:
        raise EvaluationError(f"video: --fps {args.fps} must divide the {control_hz} Hz control rate "
                              "(50, 25, 10, 5, 2, 1) so the video runs in real time")
    width, height = (args.width // 16) * 16, (args.height // 16) * 16
    if width < 64 or height < 64:
        raise EvaluationError(f"video: --width {args.width} / --height {args.height} must be at least 64 px")
    if args.strip_frames < 1 or not 0 < args.strip_scale <= 1:
        raise EvaluationError("video: --strip-frames must be >= 1 and --strip-scale in (0, 1]")
    if args.out.suffix.lower() != ".mp4":
        raise EvaluationError(f"video: --out {args.out} must name an .mp4 file")
    try:
        import imageio.v2 as imageio
    except ImportError:
        raise EvaluationError("video: writing MP4 needs imageio and imageio-ffmpeg "
                              "(pip install -r requirements.txt)") from None
    from PIL import Image

    policy = CheckpointPolicy(args.checkpoint)
    every = control_hz // args.fps
    n_steps = int(round(args.seconds / CONTROL_DT_S))
    n_frames = (n_steps + every - 1) // every
    strip_at = set(np.linspace(0, n_frames - 1, min(args.strip_frames, n_frames)).round().astype(int).tolist())
    label = f"Stage {policy.stage}: {args.checkpoint.name}"
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    strip_path = out.with_name(f"{out.stem}_strip.png")
    tmp = _tmp_beside(out)
    font = _overlay_font(max(9, height // 32))
    thumbs: list[np.ndarray] = []
    state = {"frames": 0}
    print(f"video: {label}, {args.seconds:g} s at {args.fps} fps = {n_frames} frames of {width}x{height} px",
          flush=True)

    def on_step(step: int, env: Any, info: dict) -> None:
        state["fell"] = state.get("fell", False) or info["fell"]
        if step % every:
            return
        info = dict(info, fell=state.pop("fell"))  # a fall since the last frame: this frame shows the reset
        try:
            frame = env.render()
        except Exception as exc:  # no GL context: say what to set instead of a GL traceback
            raise EvaluationError(f"video: offscreen rendering failed ({type(exc).__name__}: "
                                  f"{str(exc).splitlines()[0][:120] if str(exc) else 'no detail'}); set "
                                  "MUJOCO_GL=egl (GPU or Mesa EGL) or MUJOCO_GL=osmesa (CPU) before starting") from None
        frame = draw_torque_overlay(frame, info, label, font)
        writer.append_data(frame)
        if state["frames"] in strip_at:
            thumbs.append(np.asarray(Image.fromarray(frame).resize(
                (max(1, int(width * args.strip_scale)), max(1, int(height * args.strip_scale))), Image.LANCZOS)))
        state["frames"] += 1
        if state["frames"] % 50 == 0:
            print(f"  video: {state['frames']}/{n_frames} frames", flush=True)

    writer = imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=args.fps, codec="libx264",
                                pixelformat="yuv420p", macro_block_size=16, ffmpeg_log_level="error")
    try:
        with writer:
            run = simulate(policy, policy.stage, args.seconds, args.seed, policy.env_overrides,
                           render_size=(height, width), on_step=on_step)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    strip = np.concatenate(thumbs, axis=1)
    atomic_write(strip_path, lambda f: Image.fromarray(strip).save(f, format="PNG"))
    facts = dict(checkpoint=str(args.checkpoint), stage=policy.stage, seconds=args.seconds, fps=args.fps,
                 frames=state["frames"], size_px=[width, height], episodes=len(run["episode_lengths"]),
                 falls=int(sum(run["episode_ended"])), tau_max_nm=run["tau_max_nm"],
                 max_abs_tau_nm=float(np.max(np.abs(run["tau"]))) if run["tau"].size else 0.0)
    print(f"{label}: {facts['frames']} frames, {facts['episodes']} episode(s), {facts['falls']} fall(s), "
          f"peak |τ| {facts['max_abs_tau_nm']:.2f} N·m of {facts['tau_max_nm']:g}")
    print_wrote([out, strip_path])
    return dict(facts, outputs={"mp4": str(out), "strip": str(strip_path)})


# ==================================================================================================
# curves: learning curves of stage runs (progress.csv) side by side
# ==================================================================================================
@dataclass
class CurvesArgs:
    """Learning curves of stage runs (the stages of a job one after another; ablations, seeds, backends
    overlaid): episode length (s), return, forward speed, imitation error and every reward term's weighted
    per-step mean against environment steps (smat/learning_curves.py says how)."""

    runs: tyro.conf.Positional[list[Path]] = field(default_factory=list)
    """run folders (each holding the progress.csv a stage script writes) or progress.csv files"""
    labels: list[str] = field(default_factory=list)
    """one legend label per run, in order (default: its stage and the recorded settings in which runs of the
    same stage differ, e.g. 'Stage 4, load stage2.pt')"""
    layout: Literal["auto", "chained", "overlaid"] = "auto"
    """chained: each stage from the last step of the stage before; overlaid: every run from step 0; auto:
    chained when the runs are of more than one stage"""
    out: Path = Path("runs/eval/curves.png")
    """PNG to write (atomically)"""
    title: Optional[str] = None
    """figure title (default: the labels)"""


def run_curves(args: CurvesArgs) -> dict[str, Any]:
    """The `curves` job: one PNG of the runs' learning curves; prints first -> last numbers per run."""
    import smat.learning_curves as lc

    if not args.runs:
        raise EvaluationError("curves: give at least one run folder or progress.csv, e.g. "
                              "`evaluate.py curves runs/stage1_gait__1__* --out curves.png`")
    if args.labels and len(args.labels) != len(args.runs):
        raise EvaluationError(f"curves: {len(args.labels)} label(s) for {len(args.runs)} run(s); give one "
                              "--labels entry per run, or none")
    if args.out.suffix.lower() != ".png":
        raise EvaluationError(f"curves: --out {args.out} must name a .png file")
    try:
        paths = [lc.resolve_progress(r) for r in args.runs]
        labels = list(args.labels) or lc.run_labels([lc.run_info(p) for p in paths])
        summaries = {lbl: lc.run_summary(lc.read_progress(p)) for lbl, p in zip(labels, paths)}
        lc.plot_runs(list(zip(labels, paths)), args.out, title=args.title, layout=args.layout)
    except lc.LearningCurveError as exc:
        raise EvaluationError(str(exc)) from None
    g = lambda v, nd: "—" if v is None else f"{v:.{nd}f}"  # noqa: E731
    for lbl, sm in summaries.items():
        print(f"{lbl}: {sm['iterations']:.0f} iterations, {sm['last_step']:,.0f} steps | episode "
              f"{g(sm['length_s_first'], 2)} -> {g(sm['length_s_last'], 2)} s | return "
              f"{g(sm['charts/episodic_return_first'], 3)} -> {g(sm['charts/episodic_return_last'], 3)} | speed "
              f"{g(sm['episode/forward_speed_m_s_first'], 2)} -> {g(sm['episode/forward_speed_m_s_last'], 2)} m/s"
              f" | imitation RMSE {g(sm['episode/imitation_rmse_rad_first'], 3)} -> "
              f"{g(sm['episode/imitation_rmse_rad_last'], 3)} rad")
    print_wrote([args.out])
    return dict(runs={lbl: str(p) for lbl, p in zip(labels, paths)}, summaries=summaries,
                outputs={"png": str(args.out)})


# ==================================================================================================
# Command line
# ==================================================================================================
# name -> (options dataclass, runner). Add a job here.
@dataclass
class EffectArgs:
    """The device effect: Stage 2, SMAT, its controls, the fault case and the Stage 4 exo on the Stage 2 human,
    side by side over the same deterministic episodes, each figure with a 95 % interval (smat/effect.py)."""

    smat: Optional[Path] = None
    """the Stage 4 checkpoint whose effect is measured (human and exo); the device effect is measured on it"""
    stage2: Optional[Path] = None
    """the Stage 2 checkpoint: the baseline human (device worn, no torque) and the un-adapted wearer"""
    control_b: Optional[Path] = None
    """control (b) torque-zero: Stage 4 from the same Stage 3 with --exo-torque-scale 0"""
    control_f: Optional[Path] = None
    """control (f) reward-neutral: Stage 4 with --exo-torque-scale 0 --weights r_exo 0 r_delta_tau 0"""
    condition: list[str] = field(default_factory=list)
    """more conditions: LABEL=HUMAN[,exo=PATH|none][,tau=NM][,scale=X][,cut=S] (repeat)"""
    cut_s: Optional[float] = 3.0
    """the fault case: SMAT with its device switched off from this time of each episode (s; None: no such row)"""
    hardware_limits_nm: list[float] = field(default_factory=lambda: [10.0, 15.0])
    """the SMAT exo on the Stage 2 human at these torque limits (N m; the paper's hardware limits, Table IV)"""
    baseline: str = "Stage 2"
    """label of the condition the % changes are taken against"""
    episodes: int = 30
    """deterministic episodes per condition (seeds --seed, --seed + 1, ...)"""
    seconds: float = 10.0
    """simulated seconds per episode (50 Hz)"""
    seed: int = 0
    """first seed of the reference-state starts"""
    out_dir: Path = Path("runs/eval/effect")
    """folder for effect_metrics.json, effect_table.md and effect_fig_profile.png"""


def cli_flags(args: Any, defaults: Any) -> str:
    """The command-line flags that reproduce ``args`` (those differing from ``defaults``), for a table's record."""
    out = []
    for f in dataclasses.fields(args):
        value = getattr(args, f.name)
        if value == getattr(defaults, f.name):
            continue
        flag = "--" + f.name.replace("_", "-")
        if isinstance(value, list):
            out.append(flag + "".join(f' "{v}"' if " " in str(v) else f" {v:g}" if isinstance(v, float) else f" {v}"
                                      for v in value))
        else:
            out.append(f"{flag} {value:g}" if isinstance(value, float) else f"{flag} {value}")
    return "".join(" " + x for x in out)


def effect_conditions(args: EffectArgs) -> list:
    """The conditions of ``args``: SMAT first, then Stage 2, the controls, the fault case, the hardware limits,
    then the extra ``--condition`` entries."""
    from smat.effect import Condition, parse_condition

    conds = []
    if args.smat is not None:
        conds.append(Condition("SMAT", args.smat))
    if args.stage2 is not None:
        conds.append(Condition("Stage 2", args.stage2))
    if args.control_b is not None:
        conds.append(Condition("(b) torque-zero", args.control_b))
    if args.control_f is not None:
        conds.append(Condition("(f) reward-neutral", args.control_f))
    if args.smat is not None and args.cut_s is not None:
        conds.append(Condition(f"SMAT, device off at {args.cut_s:g} s", args.smat, cut_s=args.cut_s))
    if args.smat is not None and args.stage2 is not None:
        for nm in args.hardware_limits_nm:
            conds.append(Condition(f"SMAT exo on Stage 2 human, {nm:g} N·m", args.stage2, exo=str(args.smat),
                                   tau_max_nm=float(nm)))
    conds += [parse_condition(text) for text in args.condition]
    return conds


def run_effect(args: EffectArgs) -> dict[str, Any]:
    from smat import effect

    if args.episodes < 2:
        raise EvaluationError(f"--episodes {args.episodes}: an interval needs at least 2 episodes")
    conds = effect_conditions(args)
    if not conds:
        raise EvaluationError("effect: give --smat and --stage2 (and the controls), or --condition LABEL=PATH")
    for cond in conds:
        for path in [cond.human] + ([Path(cond.exo)] if cond.exo not in (None, "none") else []):
            if not Path(path).is_file():
                raise EvaluationError(f"condition {cond.label!r}: no such checkpoint {path}")
    controls = [c.label for c in conds if c.label.startswith(("(b)", "(f)"))]
    baseline = args.baseline if any(c.label == args.baseline for c in conds) else conds[0].label
    result = effect.measure_effect(conds, episodes=args.episodes, seconds=args.seconds, seed=args.seed,
                                   baseline=baseline, controls=controls if conds[0].label == "SMAT" else ())
    command = "python evaluate.py effect" + cli_flags(args, EffectArgs())
    result["command"] = command
    md = effect.effect_markdown(result, command)
    result["outputs"] = write_outputs(args.out_dir, "effect", result, md, {"fig_profile": effect.effect_figure(result)})
    return result


SUBCOMMANDS: dict[str, tuple[type, Callable[[Any], dict]]] = {
    "sim": (SimArgs, run_sim),
    "effect": (EffectArgs, run_effect),
    "ablation": (AblationArgs, run_ablation),
    "trial": (TrialArgs, run_trial),
    "dataset": (DatasetArgs, run_dataset),
    "video": (VideoArgs, run_video),
    "curves": (CurvesArgs, run_curves),
}


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse the subcommand and its options, run it; a bad input prints one clear error line (exit 2)."""
    args = tyro.extras.subcommand_cli_from_dict({name: cls for name, (cls, _) in SUBCOMMANDS.items()},
                                                args=argv, prog="evaluate.py",
                                                description=__doc__.split("\n\n")[0])
    runner = next(fn for cls, fn in SUBCOMMANDS.values() if isinstance(args, cls))
    try:
        runner(args)
    except EvaluationError as exc:
        print(f"evaluate.py: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
