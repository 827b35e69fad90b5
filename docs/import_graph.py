"""Draw the project's import graph, read from the code, to docs/architecture_imports.png (docs/architecture.md).

    python docs/import_graph.py                  # writes docs/architecture_imports.png
    python docs/import_graph.py --out graph.png

Every module of the repository's top level and of the two packages (``smat/``, ``exo_device/``) is read with
``ast``, not imported, as tests/test_import_layers.py reads them: an import of another project module is an
arrow from the importer down to the imported module, solid at module level, dashed inside a function (loaded
only when that function runs). The one loop the project allows, smat_env handing the vector env to
smat.warp_backend at run time, is the red dotted arrow. Modules sit in rows by how far they stand above the
floor (a module that imports nothing of the project is on the bottom row), in three columns: the top level,
the training side (``smat``) and the device side (``exo_device``). matplotlib only.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import FancyArrowPatch

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("smat", "exo_device")
RUNTIME_BACKEND = ("smat_env", "smat.warp_backend")  # the allowed loop (smat_env._warp_backend)
COLUMNS = {"top": "top level: the design's files, evaluate.py", "smat": "smat/: the training side",
           "exo_device": "exo_device/: the device side"}
COLORS = {"top": "#d9e8f5", "smat": "#e3f1dc", "exo_device": "#f9e3cf"}


def modules() -> dict[str, Path]:
    """Module name -> file: smat_env, smat.train, exo_device.contract, ... (packages' __init__ files left out:
    both are a docstring only)."""
    found = {p.stem: p for p in sorted(ROOT.glob("*.py"))}
    for pkg in PACKAGES:
        found |= {f"{pkg}.{p.stem}": p for p in sorted((ROOT / pkg).glob("*.py")) if p.stem != "__init__"}
    return found


def imports(name: str, path: Path, known: dict[str, Path]) -> dict[str, bool]:
    """The project modules ``name`` imports -> True if any of those imports is at module level."""
    out: dict[str, bool] = {}

    def target(dotted: str) -> str | None:
        parts = dotted.split(".")
        return next((".".join(parts[:k]) for k in range(len(parts), 0, -1) if ".".join(parts[:k]) in known), None)

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            names: list[str] = []
            if isinstance(child, ast.Import):
                names = [a.name for a in child.names]
            elif isinstance(child, ast.ImportFrom) and child.module:
                names = [f"{child.module}.{a.name}" for a in child.names]  # from smat import nets: smat.nets
            for dotted in names:
                hit = target(dotted)
                if hit is not None and hit != name:
                    out[hit] = out.get(hit, False) or not in_function
            visit(child, in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)))

    visit(ast.parse(path.read_text(), filename=str(path)), False)
    return out


def import_graph() -> dict[str, dict[str, bool]]:
    """importer -> {imported: at module level} for every module of ``modules()``."""
    known = modules()
    return {name: imports(name, path, known) for name, path in known.items()}


def column(name: str) -> str:
    return name.split(".")[0] if name.split(".")[0] in PACKAGES else "top"


def rows(graph: dict[str, dict[str, bool]]) -> dict[str, int]:
    """Each module's row: 0 for one that imports nothing of the project, else one above its highest import
    (the run-time backend's arrow left out: it points up)."""
    row: dict[str, int] = {}

    def level(m: str, seen: tuple[str, ...] = ()) -> int:
        if m not in row:
            if m in seen:
                raise SystemExit(f"import loop: {' -> '.join(seen + (m,))}")
            below = [level(b, seen + (m,)) for b in graph[m] if (m, b) != RUNTIME_BACKEND]
            row[m] = 1 + max(below) if below else 0
        return row[m]

    for m in graph:
        level(m)
    return row


def layout(graph: dict[str, dict[str, bool]]) -> dict[str, tuple[float, float]]:
    """(x, y) of each module: y its row, x within its column's span, ordered in the row by the mean x of the
    modules it imports and is imported by (a few sweeps, so that fewer arrows cross)."""
    row = rows(graph)
    n_rows = max(row.values()) + 1
    spans = {"top": (0.0, 0.30), "smat": (0.34, 0.78), "exo_device": (0.82, 1.0)}
    cells = {(col, r): sorted(m for m in graph if column(m) == col and row[m] == r) for col in spans
             for r in range(n_rows)}
    neighbours = {m: set(graph[m]) | {a for a in graph if m in graph[a]} for m in graph}
    pos: dict[str, tuple[float, float]] = {}

    def place() -> None:
        for (col, r), here in cells.items():
            x0, x1 = spans[col]
            for i, m in enumerate(here):
                pos[m] = (x0 + (x1 - x0) * (i + 0.5) / len(here), r / max(1, n_rows - 1))

    place()
    for _ in range(4):
        for key, here in cells.items():
            here.sort(key=lambda m: (sum(pos[n][0] for n in neighbours[m]) / max(1, len(neighbours[m])), m))
        place()
    return pos


def draw(graph: dict[str, dict[str, bool]], out: Path) -> Path:
    pos = layout(graph)
    spans = {col: (min(pos[m][0] for m in graph if column(m) == col) - 0.03,
                   max(pos[m][0] for m in graph if column(m) == col) + 0.03) for col in COLUMNS}
    fig = Figure(figsize=(15.0, 8.5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.01, 0.03, 0.98, 0.90))
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(-0.08, 1.08)
    ax.axis("off")
    for col, (x0, x1) in spans.items():
        ax.axvspan(x0, x1, color=COLORS[col], alpha=0.35, zorder=0)
        ax.text((x0 + x1) / 2, 1.065, COLUMNS[col], ha="center", va="bottom", fontsize=10, weight="bold")
    for a, targets in sorted(graph.items()):
        for b, module_level in sorted(targets.items()):
            runtime = (a, b) == RUNTIME_BACKEND
            style = dict(color="tab:red", linestyle=":", lw=1.6) if runtime else \
                dict(color="0.35", linestyle="-" if module_level else "--", lw=0.8 if module_level else 0.7)
            ax.add_patch(FancyArrowPatch(pos[a], pos[b], arrowstyle="-|>", mutation_scale=9, shrinkA=13, shrinkB=13,
                                         connectionstyle="arc3,rad=0.08", alpha=0.9 if runtime else 0.55,
                                         zorder=1, **style))
    for m, (x, y) in pos.items():
        label = m.split(".", 1)[1] if column(m) != "top" else m
        ax.text(x, y, label, ha="center", va="center", fontsize=8, zorder=2,
                bbox=dict(boxstyle="round,pad=0.3", fc=COLORS[column(m)], ec="0.3", lw=0.8))
    fig.suptitle("Imports of the project's modules (an arrow: importer -> imported; read with ast from the code)",
                 fontsize=11)
    fig.text(0.5, 0.005, "solid: module-level import   dashed: inside a function (loaded when it runs)   "
             "red dotted: smat_env -> smat.warp_backend, the run-time backend (smat_env._warp_backend)   "
             "rows: a module stands above every module it imports", ha="center", fontsize=8)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png", metadata={"Software": None})
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="docs/import_graph.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "architecture_imports.png",
                        help="PNG to write (default: docs/architecture_imports.png)")
    args = parser.parse_args(argv)
    graph = import_graph()
    print(f"wrote {draw(graph, args.out)}: {len(graph)} modules, {sum(map(len, graph.values()))} imports")
    return 0


if __name__ == "__main__":
    sys.exit(main())
