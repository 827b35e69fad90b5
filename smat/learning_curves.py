"""Learning curves of SMAT stage runs, drawn from the ``progress.csv`` each run writes (one row per PPO iteration).

    python -m smat.learning_curves runs/stage1_gait__1__1700000000 --out stage1_curves.png
    python -m smat.learning_curves runs/stage1_gait__* runs/stage2_mass__* --out stages.png

    from smat.learning_curves import plot_run, plot_runs
    plot_run("runs/stage1_gait__1__1700000000/progress.csv", "stage1_curves.png")
    plot_runs([("quick", "runs/quick/progress.csv"), ("paper", "runs/paper/progress.csv")], "compare.png")

``python evaluate.py curves RUN_DIR_OR_CSV ... --out FILE.png`` draws the same and prints first -> last numbers.

Panels, each against ``global_step`` (environment steps): episode length in seconds
(``charts/episodic_length_s``, or ``charts/episodic_length`` control steps x 0.02 s for older runs), return
(``charts/episodic_return``), forward speed (``episode/forward_speed_m_s``, m/s), imitation error
(``episode/imitation_rmse_rad``, rad) and every reward term as its **weighted per-step mean**: the term's
weight in that run times its per-episode sum (``episode/r_*``, unweighted) divided by the episode length
(``charts/episodic_length``, control steps). Per step, because a penalty's sum grows with the episode's length
however well the policy does; weighted, so the terms add up to the team reward per step (return / length,
drawn with them) and a term's size says what it weighs in that stage. Terms of weight 0 in a run are named,
not drawn. All are means over the episodes that finished in an iteration.

The weights come from the run's recorded arguments (the ``hyperparameters`` text RunLogger writes to the
run folder's TensorBoard file: ``exp_name`` gives the stage, ``weights`` the overrides) through
``smat.spec.stage_weights(stage, ...)`` (Table I, no simulator needed); without them (no TensorBoard file, or
tensorboard not installed) the stage is read from the folder name (``stage1_gait__1__...``) and the paper's
Table I weights are used, and where even the stage is unknown the panels show unweighted per-step means and
say so.

Several runs: runs of different stages are drawn one after another, each stage from the last step of the
stage before it (``layout="chained"``, the default where the runs are of more than one stage), runs of one
stage over each other from step 0 (``"overlaid"``). Legends name runs by stage and by the settings in which
they differ (seed, weights, a loaded checkpoint ...), not by their folders' timestamps (``run_labels``).

Robust to what real runs look like: a missing or all-NaN column is left out (its panel says so: older runs
lack the newer columns, and early iterations may have no finished episode yet), and iterations in which no
episode finished (NaN rows) are skipped per curve, so the line joins the iterations that have a value instead
of breaking into dots.

Only numpy and matplotlib (Agg canvas, no pyplot state) are needed, so the training loggers can call
``plot_run`` after every iteration; the PNG is written atomically (temporary file beside it, then
``os.replace``), so a reader never sees half an image. Bad input raises ``LearningCurveError`` with a
one-line message naming the file and the problem.
"""

from __future__ import annotations

import argparse
import ast
import csv
import json
import math
import os
import re
import sys
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import EngFormatter

from exo_device.contract import CONTROL_DT_S, atomic_write  # NumPy only: no smat_env, no torch here
from smat.spec import stage_weights  # Table I without a simulator

STEP_COLUMN = "global_step"
LENGTH_S_COLUMN = "charts/episodic_length_s"
LENGTH_STEPS_COLUMN = "charts/episodic_length"
RETURN_COLUMN = "charts/episodic_return"
TERM_PREFIX = "episode/r_"
# The stage scripts' default experiment names (their --exp-name), which RunLogger puts first in a run folder's
# name: ``stage1_gait__<seed>__<unix time>``. Any name starting ``stage<N>_`` is taken as stage N.
DEFAULT_EXP_NAMES = {1: "stage1_gait", 2: "stage2_mass", 3: "stage3_exo", 4: "stage4_coadapt"}
STAGE_NAME_RE = re.compile(r"^stage([1-4])_")
RUN_FOLDER_RE = re.compile(r"^(?P<exp>.+?)__(?P<seed>\d+)__(?P<time>\d+)$")
HYPERPARAMETERS_TAG = "hyperparameters/text_summary"  # RunLogger's add_text("hyperparameters", ...)
# recorded arguments that never tell two runs' settings apart (paths, bookkeeping, machine resources)
LABEL_IGNORED = frozenset({"exp_name", "save", "run_dir", "resume", "overwrite", "save_every", "env_workers",
                           "torch_threads", "device", "run_name"})
# (column, panel title, y label); episode length is handled separately (two possible columns)
MAIN_PANELS = (
    ("charts/episodic_return", "Return (mean per episode)", "return (–)"),
    ("episode/forward_speed_m_s", "Forward speed", "m/s"),
    ("episode/imitation_rmse_rad", "Imitation error (joint RMSE vs reference)", "rad"),
)
FIG_DPI = 100
COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:gray",
          "tab:olive", "tab:cyan")


class LearningCurveError(ValueError):
    """Bad input for a learning-curve plot: the message names the file and the problem."""


# --------------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------------
def resolve_progress(path: str | os.PathLike) -> Path:
    """``path`` itself if it is a file, ``path/progress.csv`` if it is a run folder."""
    p = Path(path)
    if p.is_dir():
        p = p / "progress.csv"
        if not p.is_file():
            raise LearningCurveError(f"{path}: run folder has no progress.csv")
        return p
    if not p.is_file():
        raise LearningCurveError(f"{p}: file not found (expected a run folder or its progress.csv)")
    return p


def read_progress(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The columns of a ``progress.csv`` as float arrays (empty cell or 'nan' -> NaN), rows sorted by step.

    Raises LearningCurveError for a missing/unreadable file, no header, no ``global_step`` column, no data
    rows, a ragged row or a non-numeric cell.
    """
    p = resolve_progress(path)
    try:
        with open(p, newline="", encoding="utf-8") as f:
            rows = [r for r in csv.reader(f) if r]
    except (OSError, UnicodeDecodeError) as exc:
        raise LearningCurveError(f"{p}: cannot read as a text CSV ({exc})") from None
    if not rows:
        raise LearningCurveError(f"{p}: empty file (no header row)")
    header = [h.strip() for h in rows[0]]
    if STEP_COLUMN not in header:
        raise LearningCurveError(f"{p}: missing column {STEP_COLUMN!r}; not a progress.csv of a stage run "
                                 f"(header starts {header[:4]})")
    body = rows[1:]
    if not body:
        raise LearningCurveError(f"{p}: no data rows yet (only the header)")
    data = np.full((len(body), len(header)), np.nan)
    for i, row in enumerate(body):
        # a row cut short by a crash while writing: keep what came before it
        if len(row) != len(header):
            if i == len(body) - 1 and i > 0:
                data = data[:i]
                break
            raise LearningCurveError(f"{p}, line {i + 2}: {len(row)} fields, the header has {len(header)}")
        for j, cell in enumerate(row):
            cell = cell.strip()
            if cell:
                try:
                    data[i, j] = float(cell)
                except ValueError:
                    raise LearningCurveError(f"{p}, line {i + 2}: column {header[j]!r} has a non-numeric "
                                             f"value {cell!r}") from None
    cols = {name: data[:, j] for j, name in enumerate(header)}
    order = np.argsort(cols[STEP_COLUMN], kind="stable")
    return {k: v[order] for k, v in cols.items()}


def _usable(cols: dict[str, np.ndarray], name: str) -> bool:
    return name in cols and bool(np.any(np.isfinite(cols[name])))


def episode_length_s(cols: dict[str, np.ndarray]) -> Optional[np.ndarray]:
    """Mean episode length in seconds per iteration, from ``charts/episodic_length_s`` if the run has it,
    else ``charts/episodic_length`` (control steps) x CONTROL_DT_S; None if neither has a value."""
    if _usable(cols, LENGTH_S_COLUMN):
        return cols[LENGTH_S_COLUMN]
    if _usable(cols, LENGTH_STEPS_COLUMN):
        return cols[LENGTH_STEPS_COLUMN] * CONTROL_DT_S
    return None


def reward_terms(cols: dict[str, np.ndarray]) -> list[str]:
    """Names (``r_fwd`` ...) of the reward-term columns ``episode/r_*`` with at least one value."""
    return [k[len("episode/"):] for k in cols if k.startswith(TERM_PREFIX) and _usable(cols, k)]


def _curves(cols: dict[str, np.ndarray]) -> dict[str, Optional[np.ndarray]]:
    out: dict[str, Optional[np.ndarray]] = {"length_s": episode_length_s(cols)}
    for name, _, _ in MAIN_PANELS:
        out[name] = cols[name] if _usable(cols, name) else None
    for term in reward_terms(cols):
        out[f"episode/{term}"] = cols[f"episode/{term}"]
    return out


def _check_plottable(path: Path, cols: dict[str, np.ndarray]) -> None:
    """A file with none of the learning-curve columns is not a stage run's progress.csv. Columns that exist
    but hold only NaN (no episode finished yet) are fine: their panels say so."""
    known = [LENGTH_S_COLUMN, LENGTH_STEPS_COLUMN] + [n for n, _, _ in MAIN_PANELS]
    if not any(k in cols for k in known) and not any(k.startswith(TERM_PREFIX) for k in cols):
        raise LearningCurveError(f"{path}: none of the learning-curve columns; expected some of "
                                 f"{', '.join(known + [TERM_PREFIX + '*'])}")


def run_summary(cols: dict[str, np.ndarray]) -> dict[str, Optional[float]]:
    """First and last finite value of the main curves (episode length s, return, speed, imitation error)
    and the number of iterations and steps: the numbers a person checks to see whether a run learns."""
    out: dict[str, Optional[float]] = {"iterations": float(len(cols[STEP_COLUMN])),
                                       "last_step": float(cols[STEP_COLUMN][-1])}
    for key, x in (("length_s", episode_length_s(cols)),) + tuple(
            (n, cols.get(n)) for n, _, _ in MAIN_PANELS):
        finite = x[np.isfinite(x)] if x is not None else np.array([])
        out[f"{key}_first"] = float(finite[0]) if finite.size else None
        out[f"{key}_last"] = float(finite[-1]) if finite.size else None
    return out


def summary_line(label: str, sm: dict[str, Optional[float]]) -> str:
    """``run_summary``'s numbers as one line, first -> last: iterations, steps, episode length, return, forward
    speed and imitation RMSE ("—" where a run has none)."""
    g = lambda v, nd: "—" if v is None else f"{v:.{nd}f}"  # noqa: E731
    return (f"{label}: {sm['iterations']:.0f} iterations, {sm['last_step']:,.0f} steps | episode "
            f"{g(sm['length_s_first'], 2)} -> {g(sm['length_s_last'], 2)} s | return "
            f"{g(sm['charts/episodic_return_first'], 3)} -> {g(sm['charts/episodic_return_last'], 3)} | speed "
            f"{g(sm['episode/forward_speed_m_s_first'], 2)} -> {g(sm['episode/forward_speed_m_s_last'], 2)} m/s"
            f" | imitation RMSE {g(sm['episode/imitation_rmse_rad_first'], 3)} -> "
            f"{g(sm['episode/imitation_rmse_rad_last'], 3)} rad")

def length_steps(cols: dict[str, np.ndarray]) -> Optional[np.ndarray]:
    """Mean episode length in control steps per iteration (``charts/episodic_length``, or the seconds column
    / CONTROL_DT_S); None if neither has a value."""
    if _usable(cols, LENGTH_STEPS_COLUMN):
        return cols[LENGTH_STEPS_COLUMN]
    if _usable(cols, LENGTH_S_COLUMN):
        return cols[LENGTH_S_COLUMN] / CONTROL_DT_S
    return None


def per_step_terms(cols: dict[str, np.ndarray], weights: Optional[dict[str, float]],
                   phase: Optional[tuple[int, dict[str, float]]] = None) -> dict[str, np.ndarray]:
    """Each reward term's per-step mean per iteration, ``weight x episode sum / episode length (steps)``: the
    mean over the steps of the episodes that finished (both columns are means over the same episodes). With
    ``weights`` None, unweighted. ``phase`` (step, weights): the weights of the rows after that step (the
    recipe's effort phase begins with the rollout after its walk check). Terms of weight 0 throughout are left
    out; {} without an episode-length column."""
    steps = length_steps(cols)
    if steps is None:
        return {}
    out = {}
    for term in reward_terms(cols):
        w = 1.0 if weights is None else float(weights.get(term, 0.0))
        if phase is not None and weights is not None:
            w_after = float(phase[1].get(term, 0.0))
            if w != 0.0 or w_after != 0.0:
                out[term] = np.where(cols[STEP_COLUMN] > phase[0], w_after, w) * cols[f"episode/{term}"] / steps
        elif w != 0.0:
            out[term] = w * cols[f"episode/{term}"] / steps
    return out


def reward_per_step(cols: dict[str, np.ndarray]) -> Optional[np.ndarray]:
    """The team reward per step, return / episode length: what the weighted per-step terms add up to."""
    steps = length_steps(cols)
    return cols[RETURN_COLUMN] / steps if steps is not None and _usable(cols, RETURN_COLUMN) else None


# --------------------------------------------------------------------------------------------------
# The run's settings: stage, reward weights, legend labels
# --------------------------------------------------------------------------------------------------
@dataclass
class RunInfo:
    """What a run folder says about how it was trained (``run_info``)."""

    folder: Path
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    """the arguments the run recorded; {} where none could be read"""
    stage: Optional[int] = None
    """the paper's stage 1-4; None where neither exp_name nor the folder name says"""
    weights: Optional[dict[str, float]] = None
    """the reward weight of every term in this run; None where not known"""
    weights_from: str = ""
    """where ``weights`` come from, in words (shown on the figure)"""
    phase: Optional[tuple[int, dict[str, float]]] = None
    """the recipe's effort phase: (its step, every term's weight after it), from the run folder's
    walk_checks.json and the recorded --effort-phase-weights; None where the run had none"""


def _parse_table(text: str) -> dict[str, Any]:
    """RunLogger's ``|param|value|`` Markdown table -> {param: value}, values read as Python literals where
    they are (``{'r_exo': 0.0}``, ``5e-05``, ``None``) and kept as text otherwise (paths, names)."""
    out: dict[str, Any] = {}
    for line in text.splitlines():
        line = line.strip()
        if not (line.startswith("|") and line.endswith("|")) or line in ("|param|value|", "|-|-|"):
            continue
        key, sep, value = line[1:-1].partition("|")
        if not sep:
            continue
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError, MemoryError, RecursionError):
            out[key] = value
    return out


def read_hyperparameters(run_dir: str | os.PathLike) -> dict[str, Any]:
    """The arguments a stage run recorded: RunLogger's ``hyperparameters`` text in the run folder's
    TensorBoard event file. {} where there is no event file, tensorboard is not installed, or no file holds
    that text (a run from another program)."""
    events = sorted(Path(run_dir).glob("events.out.tfevents.*"))
    if not events:
        return {}
    try:
        from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    except ImportError:
        return {}
    for path in events:
        try:
            for event in EventFileLoader(str(path)).Load():  # the text is among the first records
                for value in event.summary.value:
                    if value.tag == HYPERPARAMETERS_TAG and value.tensor.string_val:
                        return _parse_table(value.tensor.string_val[0].decode("utf-8", "replace"))
        except Exception:  # a file cut short by a crash, or not an event file: its arguments are not known
            continue
    return {}


def run_info(progress_csv: str | os.PathLike) -> RunInfo:
    """The stage and reward weights of the run whose ``progress.csv`` (or folder) this is: the stage from the
    recorded ``exp_name`` or the folder name (``stage<N>_...``), the weights from
    ``smat.spec.stage_weights(stage, <recorded --weights>)``: Table I with the run's overrides."""
    folder = resolve_progress(progress_csv).parent
    hp = read_hyperparameters(folder)
    match = STAGE_NAME_RE.match(str(hp.get("exp_name") or "")) or STAGE_NAME_RE.match(folder.name)
    info = RunInfo(folder, hp, int(match.group(1)) if match else None)
    if info.stage is None:
        return info
    overrides = hp.get("weights") if isinstance(hp.get("weights"), dict) else {}
    try:
        info.weights = stage_weights(info.stage, overrides)
    except ValueError:  # a reward term this version does not know (a run of another version)
        return info
    if not hp:
        info.weights_from = "Table I (the run's own arguments were not found)"
    else:
        info.weights_from = "Table I" + (f" with the run's {_short(overrides)}" if overrides else "")
    phase_weights = hp.get("effort_phase_weights")
    phase_step = _effort_phase_step(folder)
    if isinstance(phase_weights, dict) and phase_weights and phase_step is not None:
        info.phase = (phase_step, {**info.weights, **phase_weights})
        info.weights_from += f"; from {phase_step:,} steps (the effort phase) {_short(phase_weights)}"
    return info


def _effort_phase_step(folder: Path) -> Optional[int]:
    """The step the recipe's effort phase began at, as the run folder's walk_checks.json records it."""
    try:
        step = json.loads((folder / "walk_checks.json").read_text()).get("effort_phase_from_step")
    except (OSError, ValueError, AttributeError):
        return None
    return int(step) if isinstance(step, (int, float)) else None


def _short(value: Any) -> str:
    """A recorded setting in a few characters: dicts as k=v, paths by their file name."""
    if isinstance(value, dict):
        return " ".join(f"{k}={v:g}" if isinstance(v, (int, float)) else f"{k}={v}" for k, v in value.items()) \
            or "{}"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, str) and "/" in value:
        return Path(value).name
    return str(value)


# shown first when runs differ in them: what changes the reward or the starting point
LABEL_FIRST = ("preset", "weights", "env", "load", "seed", "backend", "total_timesteps")
LABEL_MAX_SETTINGS = 3


def run_labels(infos: Sequence[RunInfo]) -> list[str]:
    """Legend labels: ``Stage N`` (the experiment name where it is not the script's default), then the
    recorded settings in which runs of the same stage differ, e.g. ``Stage 4, load stage2.pt`` or
    ``Stage 1, seed 2``; folder names only where nothing else tells two runs apart."""
    def base(info: RunInfo) -> str:
        name = str(info.hyperparameters.get("exp_name") or "")
        if info.stage is not None:
            return f"Stage {info.stage}" + (f" ({name})" if name and name != DEFAULT_EXP_NAMES[info.stage] else "")
        match = RUN_FOLDER_RE.match(info.folder.name)
        return name or (match["exp"] if match else info.folder.name)

    bases = [base(i) for i in infos]
    labels = []
    for i, info in enumerate(infos):
        group = [j for j, b in enumerate(bases) if b == bases[i]]
        keys = sorted(set().union(*(infos[j].hyperparameters for j in group)) - LABEL_IGNORED,
                      key=lambda k: (LABEL_FIRST.index(k) if k in LABEL_FIRST else len(LABEL_FIRST), k))
        differ = [k for k in keys if len({repr(infos[j].hyperparameters.get(k)) for j in group}) > 1]
        shown = [f"{k} {_short(info.hyperparameters.get(k))}" for k in differ[:LABEL_MAX_SETTINGS]]
        if len(differ) > LABEL_MAX_SETTINGS:
            shown.append(f"+{len(differ) - LABEL_MAX_SETTINGS} more")
        labels.append(", ".join([bases[i]] + shown))
    for fallback in (lambda i: infos[i].folder.name, lambda i: str(infos[i].folder)):
        for i, label in enumerate(list(labels)):
            if labels.count(label) > 1:
                labels = [f"{lb} [{fallback(j)}]" if lb == label else lb for j, lb in enumerate(labels)]
    return labels


def step_offsets(infos: Sequence[Optional[RunInfo]], last_steps: Sequence[float],
                 layout: Literal["auto", "chained", "overlaid"] = "auto"
                 ) -> tuple[list[float], list[tuple[float, str]]]:
    """Where each run's step axis starts, and the stage starts to mark: ``chained`` puts each stage after the
    previous stage's last step (the longest run of it), ``overlaid`` starts every run at 0, ``auto`` chains
    when the runs are of more than one (known) stage."""
    stages = [i.stage if i is not None else None for i in infos]
    if layout not in ("auto", "chained", "overlaid"):
        raise LearningCurveError(f"layout {layout!r}: choose auto, chained or overlaid")
    if layout == "auto":
        layout = "chained" if None not in stages and len(set(stages)) > 1 else "overlaid"
    if layout == "overlaid":
        return [0.0] * len(stages), []
    unknown = [i.folder if i is not None else "a run" for i, st in zip(infos, stages) if st is None]
    if unknown:
        raise LearningCurveError(f"{unknown[0]}: its stage is not known (no stage<N>_ experiment or folder name), "
                                 "so it cannot be placed after the stage before it; draw the runs overlaid")
    start, x = {}, 0.0
    for st in sorted(set(stages)):
        start[st] = x
        x += max(last for s, last in zip(stages, last_steps) if s == st)
    return [start[s] for s in stages], [(start[s], f"Stage {s}") for s in sorted(start) if start[s] > 0]


# --------------------------------------------------------------------------------------------------
# Drawing
# --------------------------------------------------------------------------------------------------
def _line(ax, steps: np.ndarray, y: np.ndarray, color: str, label: Optional[str], **style) -> None:
    ok = np.isfinite(steps) & np.isfinite(y)
    x, v = steps[ok], y[ok]
    # markers while the run is short, so a one- or two-iteration run still shows its points
    ax.plot(x, v, color=color, linewidth=style.pop("linewidth", 1.4), marker="o" if x.size <= 30 else None,
            markersize=3, label=label, **style)


def _missing(ax, what: str) -> None:
    ax.text(0.5, 0.5, f"{what}:\nnot in this progress.csv\n(older run, or no episode finished yet)",
            ha="center", va="center", transform=ax.transAxes, fontsize=8, color="0.4")


STEPS_XLABEL = "environment steps (global_step)"
CHAINED_NOTE = "stages one after another: each from the last step of the stage before (dotted lines)"
PANEL_TITLE_CHARS = 40  # a term panel's title wider than this runs into its neighbour (13 in / 4 panels, 9 pt)


def _style(ax, title: str, ylabel: str, xlabel: Optional[str]) -> None:
    ax.set_title(title, fontsize=9)
    ax.set_ylabel(ylabel, fontsize=8)
    ax.grid(True, alpha=0.3)
    ax.tick_params(labelsize=7)
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))
    if xlabel:
        ax.set_xlabel(xlabel, fontsize=8)


def _stage_starts(ax, starts: Sequence[tuple[float, str]]) -> None:
    for x, _ in starts:
        ax.axvline(x, color="0.5", linestyle=":", linewidth=1.0)


def _main_panels(axes: Sequence, runs: Sequence[tuple[str, dict[str, np.ndarray]]], xlabel: Optional[str],
                 offsets: Optional[Sequence[float]] = None) -> None:
    panels = (("length_s", "Episode length", "s"),) + MAIN_PANELS
    offsets = offsets or [0.0] * len(runs)
    for ax, (key, title, ylabel) in zip(axes, panels):
        drawn = False
        for i, ((label, cols), x0) in enumerate(zip(runs, offsets)):
            y = _curves(cols)[key]
            if y is not None:
                _line(ax, cols[STEP_COLUMN] + x0, y, COLORS[i % len(COLORS)], label if len(runs) > 1 else None)
                drawn = True
        if not drawn:
            _missing(ax, key if key != "length_s" else LENGTH_S_COLUMN)
        _style(ax, title, ylabel, xlabel)


def _zero_terms(cols: dict[str, np.ndarray]) -> list[str]:
    return [t for t in reward_terms(cols) if np.all(np.nan_to_num(cols[f"episode/{t}"]) == 0.0)]


def _inactive_terms(cols: dict[str, np.ndarray], weights: Optional[dict[str, float]],
                    phase: Optional[tuple[int, dict[str, float]]] = None) -> list[str]:
    """Terms not drawn: weight 0 in this run (before and after its effort phase), or (weights unknown) 0 in
    every row."""
    if weights is None:
        return _zero_terms(cols)
    after = phase[1] if phase is not None else {}
    return [t for t in reward_terms(cols) if float(weights.get(t, 0.0)) == 0.0 and float(after.get(t, 0.0)) == 0.0]


def _new_figure(size_in: tuple[float, float]) -> Figure:
    fig = Figure(figsize=size_in, dpi=FIG_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save_png(fig: Figure, png_path: str | os.PathLike) -> Path:
    """Save atomically (exo_device.contract.atomic_write: a temporary file beside ``png_path``, fsynced, renamed)."""
    path = Path(png_path)
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=FIG_DPI))
    return path


def figure_run(cols: dict[str, np.ndarray], title: str, info: Optional[RunInfo] = None) -> Figure:
    """One run: episode length, return, speed, imitation error, and all reward terms in one panel as weighted
    per-step means (``info.weights``; unweighted where the run's weights are not known)."""
    fig = _new_figure((10.0, 7.5))
    grid = fig.add_gridspec(3, 2)
    axes = [fig.add_subplot(grid[r, c]) for r in (0, 1) for c in (0, 1)]
    _main_panels(axes, [("", cols)], xlabel=None)
    ax = fig.add_subplot(grid[2, :])
    weights = info.weights if info is not None else None
    phase = info.phase if info is not None else None
    inactive = _inactive_terms(cols, weights, phase)
    terms = {t: y for t, y in per_step_terms(cols, weights, phase).items() if t not in inactive}
    for i, (term, y) in enumerate(terms.items()):
        _line(ax, cols[STEP_COLUMN], y, COLORS[i % len(COLORS)],
              term if weights is None else f"{term} (w {weights[term]:g}" + (
                  f", then {phase[1][term]:g})" if phase is not None and phase[1][term] != weights[term] else ")"))
    total = reward_per_step(cols)
    if weights is not None and terms and total is not None:
        _line(ax, cols[STEP_COLUMN], total, "black", "sum: return / length", linestyle="--", linewidth=1.0)
    if terms:
        note = (f"weight 0 here, not drawn: {', '.join(inactive)}" if weights is not None else
                f"always 0: {', '.join(inactive)}")
        # beside the panel, not over it: the small terms lie along zero where a legend inside would cover them
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0,
                  title=textwrap.fill(note, 30) if inactive else None, title_fontsize=7)
    else:
        _missing(ax, TERM_PREFIX + "* or " + LENGTH_STEPS_COLUMN)
    if weights is not None:
        what = f"Reward terms: weighted per-step mean (weight x episode sum / episode length; {info.weights_from})"
    else:
        what = "Reward terms: unweighted per-step mean (episode sum / episode length; the run's weights are unknown)"
    _style(ax, what, "reward per control step", xlabel=STEPS_XLABEL)
    fig.suptitle(title, fontsize=10)
    return fig


def figure_runs(runs: Sequence[tuple[str, dict[str, np.ndarray]]], title: str,
                infos: Optional[Sequence[Optional[RunInfo]]] = None,
                layout: Literal["auto", "chained", "overlaid"] = "auto") -> Figure:
    """Several runs: the four main panels in a row, then one small panel per reward term (weighted per-step
    means; a run where the term has weight 0 does not draw it), each run offset as ``step_offsets`` says."""
    infos = list(infos) if infos is not None else [None] * len(runs)
    offsets, starts = step_offsets(infos, [float(np.nanmax(c[STEP_COLUMN])) for _, c in runs], layout)
    xlabel = "environment steps" if starts else STEPS_XLABEL
    weights = [i.weights if i is not None else None for i in infos]
    phases = [i.phase if i is not None else None for i in infos]
    terms: list[str] = []
    for _, cols in runs:
        terms += [t for t in reward_terms(cols) if t not in terms]
    # per term: the runs that draw it (weight known and not 0, or weights unknown and the term not always 0)
    drawers = {t: [k for k, (_, cols) in enumerate(runs) if t in reward_terms(cols)
                   and t not in _inactive_terms(cols, weights[k], phases[k])] for t in terms}
    nowhere = [t for t in terms if not drawers[t]]
    terms = [t for t in terms if drawers[t]]
    ncol = 4
    nterm_rows = max(1, math.ceil(len(terms) / ncol))
    fig = _new_figure((13.0, 3.0 * (1 + nterm_rows) + 0.9))
    grid = fig.add_gridspec(1 + nterm_rows, ncol)
    main = [fig.add_subplot(grid[0, c]) for c in range(4)]
    _main_panels(main, runs, xlabel, offsets)
    for ax in main:
        _stage_starts(ax, starts)
    handles, labels = main[0].get_legend_handles_labels()
    for ax in main[1:]:
        if not handles:
            handles, labels = ax.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncol=min(6, len(labels)), fontsize=8)
    all_known = all(w is not None for w in weights)
    kind = "weighted per-step mean" if all_known else (
        "unweighted per-step mean" if not any(w is not None for w in weights) else
        "per-step mean, weighted where the run's weights are known")
    for k, term in enumerate(terms):
        ax = fig.add_subplot(grid[1 + k // ncol, k % ncol])
        for i, (label, cols) in enumerate(runs):
            if i in drawers[term]:
                y = per_step_terms(cols, weights[i], phases[i]).get(term)
                if y is not None:
                    _line(ax, cols[STEP_COLUMN] + offsets[i], y, COLORS[i % len(COLORS)], label)
        _stage_starts(ax, starts)
        skipped = [runs[i][0] for i in range(len(runs)) if i not in drawers[term] and term in reward_terms(runs[i][1])]
        head = f"{term}: {kind}" + (f"; weight 0 in {', '.join(skipped)} (not drawn)" if skipped else "")
        _style(ax, textwrap.fill(head, PANEL_TITLE_CHARS), "reward per step",
               xlabel=xlabel if k // ncol == nterm_rows - 1 else None)
    if not terms:
        _missing(fig.add_subplot(grid[1, :]), TERM_PREFIX + "*")
    notes = ([CHAINED_NOTE] if starts else []) + (
        [f"reward terms of weight 0 in every run (not drawn): {', '.join(nowhere)}"] if nowhere else [])
    fig.suptitle("\n".join([title] + notes), fontsize=10)
    return fig


def plot_run(progress_csv: str | os.PathLike, png_path: str | os.PathLike, title: Optional[str] = None) -> Path:
    """Draw one run's learning curve (see the module docstring) into ``png_path``; returns the path.

    ``progress_csv`` is the run's ``progress.csv`` or its folder; ``title`` defaults to the folder name.
    """
    p = resolve_progress(progress_csv)
    cols = read_progress(p)
    _check_plottable(p, cols)
    n = len(cols[STEP_COLUMN])
    fig = figure_run(cols, title or f"{p.parent.name}: learning curve ({n} iteration{'s' if n != 1 else ''})",
                     run_info(p))
    return _save_png(fig, png_path)


def plot_runs(runs: Sequence[tuple[Optional[str], str | os.PathLike]], png_path: str | os.PathLike,
              title: Optional[str] = None, layout: Literal["auto", "chained", "overlaid"] = "auto") -> Path:
    """Draw several runs (``[(label, progress_csv_or_run_dir), ...]``: stages, ablations, seeds, backends),
    one colour per run, into ``png_path``; a label None is made by ``run_labels``. Returns the path."""
    if not runs:
        raise LearningCurveError("plot_runs: no runs given")
    loaded, infos = [], []
    for _, path in runs:
        p = resolve_progress(path)
        cols = read_progress(p)
        _check_plottable(p, cols)
        loaded.append(cols)
        infos.append(run_info(p))
    made = run_labels(infos)
    labels = [str(label) if label is not None else made[i] for i, (label, _) in enumerate(runs)]
    fig = figure_runs(list(zip(labels, loaded)), title or f"Learning curves: {', '.join(labels)}", infos, layout)
    return _save_png(fig, png_path)


# --------------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------------
def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m smat.learning_curves RUN [RUN ...] --out FILE.png``; a bad input is one ``error:`` line, exit
    2."""
    doc = __doc__.split("\n\n")
    parser = argparse.ArgumentParser(
        prog="python -m smat.learning_curves", formatter_class=argparse.RawDescriptionHelpFormatter,
        description=doc[0] + "\n\n" + doc[1] + "\n\nOne run: its panels and all its reward terms in one panel "
                    "(as the learning_curve.png a stage run writes). Several: overlaid, or one stage after "
                    "another (--layout).")
    parser.add_argument("runs", nargs="+", metavar="RUN", help="run folder (holding progress.csv) or progress.csv")
    parser.add_argument("--out", default="learning_curves.png", help="PNG to write (default: %(default)s)")
    parser.add_argument("--labels", nargs="+", default=None,
                        help="one legend label per run (default: stage and the settings in which the runs differ)")
    parser.add_argument("--title", default=None, help="figure title (default: the folder name or the labels)")
    parser.add_argument("--layout", choices=("auto", "chained", "overlaid"), default="auto",
                        help="several runs: chained = each stage after the previous one's last step, overlaid = "
                             "all from step 0, auto = chained when they are of more than one stage (default)")
    args = parser.parse_args(argv)
    try:
        if not args.out.lower().endswith(".png"):
            raise LearningCurveError(f"--out {args.out} must name a .png file")
        if args.labels is not None and len(args.labels) != len(args.runs):
            raise LearningCurveError(f"{len(args.labels)} label(s) for {len(args.runs)} run(s); give one per run, "
                                     "or none")
        if len(args.runs) == 1 and args.labels is None:
            path = plot_run(args.runs[0], args.out, title=args.title)
        else:
            labels = args.labels or [None] * len(args.runs)
            path = plot_runs(list(zip(labels, args.runs)), args.out, title=args.title, layout=args.layout)
    except LearningCurveError as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
