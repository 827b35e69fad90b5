"""Output helpers shared by every analysis: atomic JSON / Markdown / PNG writers, number formats, Markdown
tables and the pyplot-free figures (Agg canvas: files only, headless, no global backend change)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from exo_device.contract import atomic_write

FIG_DPI = 150
FIG7_SIZE_IN = (6.4, 7.2)  # 960 x 1080 px
FIG6_SIZE_IN = (6.4, 6.0)  # 960 x 900 px
CONDITION_COLORS = {0.0: "tab:blue", 10.0: "tab:green", 15.0: "tab:red"}  # the paper's Fig. 7
SPEED_COLORS = {0.6: "tab:blue", 1.2: "tab:green", 1.8: "tab:red"}  # the paper's Fig. 6
CYCLE_XLABEL = "Gait cycle (%, 0 = peak hip flexion)"


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        # JSON has no NaN; 7 significant digits are far below any measurement error here
        return float(f"{obj:.7g}") if math.isfinite(obj) else None
    if isinstance(obj, (np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, (Path, frozenset, set)):
        return str(obj) if isinstance(obj, Path) else sorted(obj)
    return obj


def write_json(path: Path, data: Any) -> None:
    """Write ``data`` as indented JSON atomically (NumPy types converted, floats to 7 significant digits,
    NaN/inf written as null)."""
    text = json.dumps(_jsonable(data), indent=2, allow_nan=False) + "\n"
    atomic_write(path, lambda f: f.write(text), mode="w")


def write_text(path: Path, text: str) -> None:
    """Write a text file atomically (UTF-8)."""
    atomic_write(path, lambda f: f.write(text), mode="w")


def fmt_num(x: Optional[float], nd: int = 2) -> str:
    """A number with ``nd`` decimals, or an em dash when missing."""
    if x is None or not np.isfinite(x):
        return "—"
    return f"{x:.{nd}f}"


def fmt_mean_sd(mean: Optional[float], sd: Optional[float], nd: int = 2) -> str:
    """"mean ± sd" (just the mean when sd is missing)."""
    if sd is None or not np.isfinite(sd):
        return fmt_num(mean, nd)
    return f"{fmt_num(mean, nd)} ± {fmt_num(sd, nd)}"


def fmt_range(lo_hi: tuple[float, float], nd: int = 1) -> str:
    return f"{lo_hi[0]:.{nd}f}–{lo_hi[1]:.{nd}f}"


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub Markdown table (first column left-aligned, the others right-aligned)."""
    def cell(v: Any) -> str:
        return fmt_num(v) if isinstance(v, (float, np.floating)) else str(v).replace("|", "\\|")
    lines = ["| " + " | ".join(cell(h) for h in headers) + " |",
             "|" + "|".join([":---"] + ["---:"] * (len(headers) - 1)) + "|"]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def new_figure(nrows: int, ncols: int = 1, size_in: tuple[float, float] = FIG7_SIZE_IN, title: str = "",
               sharex: bool = True) -> tuple[Figure, np.ndarray]:
    """A pyplot-free Agg Figure (no global state) of ``size_in`` inches at ``FIG_DPI``, and its axes."""
    fig = Figure(figsize=size_in, dpi=FIG_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig, axes


def plot_mean_band(ax: Any, pct: np.ndarray, mean: np.ndarray, sd: Optional[np.ndarray], color: str, label: str,
                   linestyle: str = "-", linewidth: float = 2.0) -> None:
    """A mean curve with a ±1 SD shaded band over the gait cycle."""
    ax.plot(pct, mean, color=color, linestyle=linestyle, linewidth=linewidth, label=label)
    if sd is not None and np.any(sd):
        ax.fill_between(pct, mean - sd, mean + sd, color=color, alpha=0.2, linewidth=0)


def style_cycle_axis(ax: Any, ylabel: str, title: str = "", xlabel: bool = False) -> None:
    """Label a gait-cycle axis (units in the label), 0-100 %, grid and a zero line."""
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize=9)
    if xlabel:
        ax.set_xlabel(CYCLE_XLABEL)
    ax.set_xlim(0, 100)
    ax.axhline(0.0, color="0.6", linewidth=0.6)
    ax.grid(True, alpha=0.3)


def save_figure(fig: Figure, path: Path) -> None:
    """Save a Figure as PNG at ``FIG_DPI`` atomically (pixel size = figure inches × FIG_DPI)."""
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=FIG_DPI))


def print_wrote(paths: Iterable[Path | str]) -> None:
    """The line every job ends its report with: ``wrote`` and the files it wrote, in order."""
    print("wrote " + ", ".join(str(p) for p in paths))


def write_outputs(out_dir: Path, job: str, numbers: Mapping[str, Any], markdown: str, figures: Mapping[str, Figure],
                  *, warnings: Sequence[str] = (), notes: Sequence[str] = ()) -> dict[str, str]:
    """The one ending of the table jobs (sim, ablation, trial, dataset): write ``<job>_metrics.json``
    (``numbers``), ``<job>_table.md`` (``markdown``) and ``<job>_<name>.png`` per entry of ``figures`` into
    ``out_dir``, each atomically; then print each of ``warnings`` to stderr (``warning: ...``), the table,
    the ``wrote`` line and each of ``notes``. Returns the paths written, by kind (``json``, ``markdown``, the
    figure names), as strings: the job's ``outputs``."""
    out_dir = Path(out_dir)
    paths = {"json": out_dir / f"{job}_metrics.json", "markdown": out_dir / f"{job}_table.md"}
    write_json(paths["json"], numbers)
    write_text(paths["markdown"], markdown)
    for name, fig in figures.items():
        paths[name] = out_dir / f"{job}_{name}.png"
        save_figure(fig, paths[name])
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(markdown)
    print_wrote(paths.values())
    for line in notes:
        print(line)
    return {k: str(v) for k, v in paths.items()}
