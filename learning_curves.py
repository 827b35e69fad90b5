"""Learning curves of SMAT stage runs, drawn from the ``progress.csv`` each run writes (one row per PPO iteration).

    from learning_curves import plot_run, plot_runs
    plot_run("runs/stage1_gait__1__1700000000/progress.csv", "stage1_curves.png")
    plot_runs([("quick", "runs/quick/progress.csv"), ("paper", "runs/paper/progress.csv")], "compare.png")

or, from the command line, ``python evaluate.py curves RUN_DIR_OR_CSV ... --labels ... --out FILE.png``.

Panels, each against ``global_step`` (environment steps): episode length in seconds
(``charts/episodic_length_s``, or ``charts/episodic_length`` control steps x 0.02 s for older runs), return
(``charts/episodic_return``), forward speed (``episode/forward_speed_m_s``, m/s), imitation error
(``episode/imitation_rmse_rad``, rad) and the per-episode sum of every reward term (``episode/r_*``,
unweighted, in the order the file has them). All are means over the episodes that finished in an iteration.

Robust to what real runs look like: a missing or all-NaN column is left out (its panel says so: older runs
lack the newer columns, and early iterations may have no finished episode yet), and iterations in which no episode finished (NaN rows) are skipped per curve, so
the line joins the iterations that have a value instead of breaking into dots. Reward terms that are 0 in
every row (inactive in that stage) are named, not drawn.

Only numpy and matplotlib (Agg canvas, no pyplot state) are needed, so the training loggers can call
``plot_run`` after every iteration; the PNG is written atomically (temporary file beside it, then
``os.replace``), so a reader never sees half an image. Bad input raises ``LearningCurveError`` with a
one-line message naming the file and the problem.
"""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import EngFormatter

CONTROL_DT_S = 0.02  # s per control step (50 Hz); the same as smat_env.CONTROL_DT_S (a test checks)
STEP_COLUMN = "global_step"
LENGTH_S_COLUMN = "charts/episodic_length_s"
LENGTH_STEPS_COLUMN = "charts/episodic_length"
TERM_PREFIX = "episode/r_"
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


# --------------------------------------------------------------------------------------------------
# Drawing
# --------------------------------------------------------------------------------------------------
def _line(ax, steps: np.ndarray, y: np.ndarray, color: str, label: Optional[str]) -> None:
    ok = np.isfinite(steps) & np.isfinite(y)
    x, v = steps[ok], y[ok]
    # markers while the run is short, so a one- or two-iteration run still shows its points
    ax.plot(x, v, color=color, linewidth=1.4, marker="o" if x.size <= 30 else None, markersize=3, label=label)


def _missing(ax, what: str) -> None:
    ax.text(0.5, 0.5, f"{what}:\nnot in this progress.csv\n(older run, or no episode finished yet)",
            ha="center", va="center", transform=ax.transAxes, fontsize=8, color="0.4")


def _style(ax, title: str, ylabel: str, xlabel: bool) -> None:
    ax.set_title(title, fontsize=9)
    ax.set_ylabel(ylabel, fontsize=8)
    ax.grid(True, alpha=0.3)
    ax.tick_params(labelsize=7)
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))
    if xlabel:
        ax.set_xlabel("environment steps (global_step)", fontsize=8)


def _main_panels(axes: Sequence, runs: Sequence[tuple[str, dict[str, np.ndarray]]], xlabel: bool) -> None:
    panels = (("length_s", "Episode length", "s"),) + MAIN_PANELS
    for ax, (key, title, ylabel) in zip(axes, panels):
        drawn = False
        for i, (label, cols) in enumerate(runs):
            y = _curves(cols)[key]
            if y is not None:
                _line(ax, cols[STEP_COLUMN], y, COLORS[i % len(COLORS)], label if len(runs) > 1 else None)
                drawn = True
        if not drawn:
            _missing(ax, key if key != "length_s" else LENGTH_S_COLUMN)
        _style(ax, title, ylabel, xlabel)


def _zero_terms(cols: dict[str, np.ndarray]) -> list[str]:
    return [t for t in reward_terms(cols) if np.all(np.nan_to_num(cols[f"episode/{t}"]) == 0.0)]


def _new_figure(size_in: tuple[float, float]) -> Figure:
    fig = Figure(figsize=size_in, dpi=FIG_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save_png(fig: Figure, png_path: str | os.PathLike) -> Path:
    """Save atomically (exo_contract.atomic_write: a temporary file beside ``png_path``, fsynced, renamed)."""
    from exo_contract import atomic_write  # NumPy only: this module stays free of smat_env and torch

    path = Path(png_path)
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=FIG_DPI))
    return path


def figure_run(cols: dict[str, np.ndarray], title: str) -> Figure:
    """One run: episode length, return, speed, imitation error, and all reward terms in one panel."""
    fig = _new_figure((10.0, 7.5))
    grid = fig.add_gridspec(3, 2)
    axes = [fig.add_subplot(grid[r, c]) for r in (0, 1) for c in (0, 1)]
    _main_panels(axes, [("", cols)], xlabel=False)
    ax = fig.add_subplot(grid[2, :])
    zero = _zero_terms(cols)
    drawn = [t for t in reward_terms(cols) if t not in zero]
    for i, term in enumerate(drawn):
        _line(ax, cols[STEP_COLUMN], cols[f"episode/{term}"], COLORS[i % len(COLORS)], term)
    if drawn:
        ax.legend(fontsize=7, ncol=min(5, len(drawn)), loc="best",
                  title=f"always 0: {', '.join(zero)}" if zero else None, title_fontsize=7)
    else:
        _missing(ax, TERM_PREFIX + "*")
    _style(ax, "Reward terms: per-episode sum (unweighted)", "sum per episode", xlabel=True)
    fig.suptitle(title, fontsize=10)
    return fig


def figure_runs(runs: Sequence[tuple[str, dict[str, np.ndarray]]], title: str) -> Figure:
    """Several runs overlaid: the four main panels in a row, then one small panel per reward term."""
    terms: list[str] = []
    for _, cols in runs:
        terms += [t for t in reward_terms(cols) if t not in terms]
    ncol = 4
    nterm_rows = max(1, math.ceil(len(terms) / ncol))
    fig = _new_figure((13.0, 3.0 * (1 + nterm_rows) + 0.6))
    grid = fig.add_gridspec(1 + nterm_rows, ncol)
    main = [fig.add_subplot(grid[0, c]) for c in range(4)]
    _main_panels(main, runs, xlabel=True)
    handles, labels = main[0].get_legend_handles_labels()
    for ax in main[1:]:
        if not handles:
            handles, labels = ax.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncol=min(6, len(labels)), fontsize=8)
    for k, term in enumerate(terms):
        ax = fig.add_subplot(grid[1 + k // ncol, k % ncol])
        for i, (label, cols) in enumerate(runs):
            if _usable(cols, f"episode/{term}"):
                _line(ax, cols[STEP_COLUMN], cols[f"episode/{term}"], COLORS[i % len(COLORS)], label)
        _style(ax, f"{term} (per-episode sum)", "sum", xlabel=(k // ncol == nterm_rows - 1))
    if not terms:
        _missing(fig.add_subplot(grid[1, :]), TERM_PREFIX + "*")
    fig.suptitle(title, fontsize=10)
    return fig


def plot_run(progress_csv: str | os.PathLike, png_path: str | os.PathLike, title: Optional[str] = None) -> Path:
    """Draw one run's learning curve (see the module docstring) into ``png_path``; returns the path.

    ``progress_csv`` is the run's ``progress.csv`` or its folder; ``title`` defaults to the folder name.
    """
    p = resolve_progress(progress_csv)
    cols = read_progress(p)
    _check_plottable(p, cols)
    n = len(cols[STEP_COLUMN])
    fig = figure_run(cols, title or f"{p.parent.name}: learning curve ({n} iteration{'s' if n != 1 else ''})")
    return _save_png(fig, png_path)


def plot_runs(runs: Sequence[tuple[str, str | os.PathLike]], png_path: str | os.PathLike,
              title: Optional[str] = None) -> Path:
    """Draw several runs (``[(label, progress_csv_or_run_dir), ...]``: ablations, seeds, backends) overlaid,
    one colour per run, into ``png_path``; returns the path."""
    if not runs:
        raise LearningCurveError("plot_runs: no runs given")
    loaded = []
    for label, path in runs:
        p = resolve_progress(path)
        cols = read_progress(p)
        _check_plottable(p, cols)
        loaded.append((str(label), cols))
    fig = figure_runs(loaded, title or f"Learning curves: {', '.join(lbl for lbl, _ in loaded)}")
    return _save_png(fig, png_path)
