"""The project's modules import each other without loops (issue #19, "a ground floor without loops").

Every top-level ``*.py`` of the repository, of ``bench/`` and of the two packages (``smat/``, ``exo_device/``; their
modules named ``smat.train``, ``exo_device.contract``, ...) is read with ``ast`` (not imported), and every import of
another project module is an edge, those inside functions included: a loop through a function-level import is a
loop all the same, it only fails later. ``from smat import nets`` is an import of ``smat.nets``; ``import
smat.nets`` or ``from smat.nets import X`` as well. The one loop allowed is the backend chosen at run time:
``smat_env`` hands the vector env to ``smat.warp_backend`` (which builds on smat_env), importing it in one function
only, so that warp and mujoco_warp stay optional.
"""

import ast
import importlib.util
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("smat", "exo_device")


def _module_name(path: Path) -> str:
    """``smat_env`` for smat_env.py, ``smat.train`` for smat/train.py, ``smat`` for smat/__init__.py."""
    rel = path.relative_to(ROOT).with_suffix("")
    if rel.parts[0] in PACKAGES:
        parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
        return ".".join(parts)
    return rel.name  # a top-level module, or a bench/ script (run with bench/ on sys.path)


PROJECT = {_module_name(p): p for p in sorted(ROOT.glob("*.py")) + sorted(ROOT.glob("bench/*.py"))
           + [q for pkg in PACKAGES for q in sorted((ROOT / pkg).glob("*.py"))]}
# (importer, imported) -> the one function that may hold that import; nowhere else, not at module level.
ALLOWED = {("smat_env", "smat.warp_backend"): "_warp_backend"}


def all_imports(path: Path) -> list[tuple[str, int, str]]:
    """(imported module, line, enclosing function or '<module>') for every import in ``path``, the project's and
    every other package's: ``import a.b`` gives ``a.b``, ``from a import b`` gives ``a.b`` where that is a project
    module (``from smat import nets``) and ``a`` otherwise, ``importlib.import_module("a")`` gives ``a``."""
    found = []

    def visit(node, scope):
        for child in ast.iter_child_nodes(node):
            names = []
            if isinstance(child, ast.Import):
                names = [alias.name for alias in child.names]
            elif isinstance(child, ast.ImportFrom):
                assert child.level == 0, f"{path.name}:{child.lineno}: a relative import (the project's are absolute)"
                names = [f"{child.module}.{alias.name}" if f"{child.module}.{alias.name}" in PROJECT else child.module
                         for alias in child.names]
            elif (isinstance(child, ast.Call) and child.args and isinstance(child.args[0], ast.Constant)
                  and isinstance(child.args[0].value, str)
                  and (getattr(child.func, "attr", None) == "import_module"
                       or getattr(child.func, "id", None) in ("import_module", "__import__"))):
                names = [child.args[0].value]  # importlib.import_module("smat_x") is an import as well
            for name in dict.fromkeys(names):
                found.append((name, child.lineno, scope))
            inner = child.name if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)) else scope
            visit(child, inner)

    visit(ast.parse(path.read_text(), filename=str(path)), "<module>")
    return found


def project_module(name: str) -> str | None:
    """The project module a dotted import name loads: the longest one it starts with (smat.nets.X -> smat.nets)."""
    parts = name.split(".")
    return next((".".join(parts[:k]) for k in range(len(parts), 0, -1) if ".".join(parts[:k]) in PROJECT), None)


def project_imports(path: Path) -> list[tuple[str, int, str]]:
    """(imported project module, line, enclosing function or '<module>') for every import of another project
    module in ``path``."""
    found = []
    for name, line, scope in all_imports(path):
        hit = project_module(name)
        if hit is not None and hit != _module_name(path) and (hit, line, scope) not in found:
            found.append((hit, line, scope))
    return found


def import_graph() -> dict[str, dict[str, list[tuple[int, str]]]]:
    """importer -> imported -> [(line, scope)], without the allowed import."""
    graph: dict[str, dict[str, list[tuple[int, str]]]] = {m: {} for m in PROJECT}
    for module, path in PROJECT.items():
        for imported, line, scope in project_imports(path):
            if ALLOWED.get((module, imported)) == scope:
                continue
            graph[module].setdefault(imported, []).append((line, scope))
    return graph


def loops(graph) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def strongconnect(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    return out


def a_cycle(graph, component) -> list[str]:
    """One shortest cycle through the component's first module (breadth first)."""
    start = component[0]
    paths = {start: [start]}
    queue = [start]
    while queue:
        v = queue.pop(0)
        for w in sorted(graph[v]):
            if w == start:
                return paths[v] + [start]
            if w in component and w not in paths:
                paths[w] = paths[v] + [w]
                queue.append(w)
    raise AssertionError(f"{component} is not a loop")


def describe(graph, component) -> str:
    edges = [f"    {a} -> {b}: "
             + ", ".join(f"{PROJECT[a].relative_to(ROOT)}:{line} ({scope})" for line, scope in sites)
             for a in component for b, sites in sorted(graph[a].items()) if b in component]
    return "  " + " -> ".join(a_cycle(graph, component)) + ", among the imports\n" + "\n".join(edges)


def test_the_scan_sees_imports_inside_functions():
    """Without this the loop test could pass by missing the imports it is about."""
    scope_of = {imported: scope for imported, _, scope in project_imports(PROJECT["smat_env"])}
    assert scope_of.get("smat.warp_backend") == ALLOWED[("smat_env", "smat.warp_backend")]
    assert ("smat_env", "<module>") in {(m, s) for m, _, s in project_imports(PROJECT["smat.warp_backend"])}
    # the packages' modules are read too, under their dotted names, in every import form
    assert {"smat", "smat.train", "smat.nets", "exo_device", "exo_device.contract", "deploy_exo"} <= set(PROJECT)
    sites = lambda module: {(m, s) for m, _, s in project_imports(PROJECT[module])}  # noqa: E731
    assert ("smat.nets", "<module>") in sites("smat.export")  # import smat.nets
    assert ("smat.train", "<module>") in sites("smat.nets")  # from smat.train import ...
    assert ("smat.effect", "run_effect") in sites("evaluate")  # from smat import effect
    looped = {"a": {"b": [(1, "f")]}, "b": {"a": [(2, "<module>")]}, "c": {"a": [(3, "<module>")]}}
    assert loops(looped) == [["a", "b"]] and a_cycle(looped, ["a", "b"]) == ["a", "b", "a"]


def test_no_import_loops():
    graph = import_graph()
    found = loops(graph)
    assert not found, "import loops among the project's modules:\n" + "\n".join(
        describe(graph, c) for c in found)


def test_smat_warp_is_imported_in_one_place():
    """The allowed exception stays one function, not a module-level import that would load warp for all."""
    sites = [(line, scope) for imported, line, scope in project_imports(PROJECT["smat_env"])
             if imported == "smat.warp_backend"]
    assert len(sites) == 1 and sites[0][1] == ALLOWED[("smat_env", "smat.warp_backend")], sites


def test_exo_contract_imports_no_project_module():
    """exo_device.contract is the floor that the device program stands on: NumPy only, nothing of the project (not
    even inside a function: reading a checkpoint into an ExoPolicy is smat.export's)."""
    assert project_imports(PROJECT["exo_device.contract"]) == []


# The device side: deploy_exo.py and the exo_device package, all that is copied to the device.
DEVICE_SIDE = sorted(m for m in PROJECT if m == "deploy_exo" or m.split(".")[0] == "exo_device")
DEVICE_PACKAGES = {"numpy", "can", "tyro"}  # requirements-device.txt (numpy, python-can, tyro)
# The two code paths of deploy_exo that read a stage checkpoint (--export; a .pt given as --policy) import the
# training side's export there, at run time, and say so when torch is missing: never on the device's own path.
DEVICE_ALLOWED = {("deploy_exo", "smat.export"): {"build_controller", "main"}}


def test_the_device_side_imports_nothing_of_the_training_side():
    """deploy_exo and exo_device/* import, anywhere in the file, only the standard library, what
    requirements-device.txt installs and each other: neither torch, MuJoCo, smat_env nor smat.* (the one exception
    being the export above, inside its two functions)."""
    assert DEVICE_SIDE[:2] == ["deploy_exo", "exo_device"] and "exo_device.contract" in DEVICE_SIDE
    problems, allowed_seen = [], set()
    for module in DEVICE_SIDE:
        for name, line, scope in all_imports(PROJECT[module]):
            top, hit = name.split(".")[0], project_module(name)
            where = f"{PROJECT[module].relative_to(ROOT)}:{line} ({scope}): import {name}"
            if hit is not None:
                if hit in DEVICE_SIDE:
                    continue
                if scope in DEVICE_ALLOWED.get((module, hit), ()):
                    allowed_seen.add(scope)
                    continue
                problems.append(f"{where}: the training side")
            elif top not in sys.stdlib_module_names and top not in DEVICE_PACKAGES:
                problems.append(f"{where}: not in requirements-device.txt")
    assert not problems, "\n".join(problems)
    assert allowed_seen == DEVICE_ALLOWED[("deploy_exo", "smat.export")], allowed_seen  # the exception is still there


def test_the_training_side_uses_only_the_contract_of_the_device_package():
    """smat_env, smat.* and evaluate may import exo_device.contract (the NumPy policy contract), nothing else of
    the device side: the motors, the loop and the operator are the device's."""
    users = {m: sorted({i for i, _, _ in project_imports(p) if i in DEVICE_SIDE}) for m, p in PROJECT.items()
             if m not in DEVICE_SIDE and m not in ("bench_deploy",)}  # the deployment benchmark times the device loop
    wrong = {m: [i for i in used if i != "exo_device.contract"] for m, used in users.items()}
    assert not {m: w for m, w in wrong.items() if w}, wrong
    assert "exo_device.contract" in users["smat_env"]


def test_the_architecture_picture_reads_the_same_imports(tmp_path):
    """docs/import_graph.py draws docs/architecture_imports.png from the code: its graph is the one read here (the
    same modules, the same imports, module level or inside a function; bench/ and the packages' docstring-only
    __init__ files aside), and it draws."""
    spec = importlib.util.spec_from_file_location("import_graph", ROOT / "docs" / "import_graph.py")
    drawing = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(drawing)
    drawn = drawing.import_graph()
    assert set(drawn) == {m for m in PROJECT if not PROJECT[m].is_relative_to(ROOT / "bench")} - set(PACKAGES)
    for module, targets in drawn.items():
        sites = [(m, s) for m, _, s in project_imports(PROJECT[module]) if m not in PACKAGES]
        assert targets == {m: any(x == m and s == "<module>" for x, s in sites) for m, _ in sites}, module
    assert drawn["smat_env"]["smat.warp_backend"] is False and drawing.RUNTIME_BACKEND == next(iter(ALLOWED))
    out = drawing.draw(drawn, tmp_path / "imports.png")
    assert out.stat().st_size > 50_000


def test_smat_nets_reads_a_checkpoint_without_the_simulator(tmp_path):
    """Reading a checkpoint's networks needs torch, not MuJoCo or gymnasium: in a fresh interpreter, write a
    small checkpoint, read its networks back, and look at what got imported."""
    code = f"""
import sys
import smat.nets, smat.train
human, critic = smat.nets.HumanActor(145), smat.nets.Critic()
normalizer = dict(human=smat.nets.RunningMeanStd((145,)).state_dict(),
                  critic=smat.nets.RunningMeanStd((169,)).state_dict())
ckpt = dict(version=smat.train.CHECKPOINT_VERSION, stage=1, human=human.state_dict(), exo=None,
            critic=critic.state_dict(), normalizer=normalizer, args={{}}, global_step=0, optimizer=None)
smat.train.save_checkpoint({str(tmp_path / 'stage1.pt')!r}, ckpt)
nets = smat.nets.load_networks({str(tmp_path / 'stage1.pt')!r})
assert nets.human is not None and nets.critic is not None
bad = [m for m in ("mujoco", "gymnasium", "smat_env") if m in sys.modules]
assert not bad, bad
"""
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]


def test_smat_nets_names_are_the_simulations():
    """The networks' source reads ``smat_env.<name>`` as the stage scripts' copies do; in smat.nets that is a
    namespace of the same objects, taken from the modules without a simulator."""
    import smat_env
    import smat.nets

    names = vars(smat.nets.smat_env)
    assert set(names) == {"N_MUSCLES", "EXO_OBS_DIM", "EXO_OBS_MIRROR", "CRITIC_OBS_DIM", "CheckpointError"}
    for name, value in names.items():
        assert value is getattr(smat_env, name), name


def test_gait_analysis_stands_on_numpy_only_modules():
    """evaluate.py's analysis library imports of the project only what needs no simulator or torch, anywhere
    in the file (a function-level import of smat_env would load MuJoCo as soon as that function ran)."""
    assert {m for m, _, _ in project_imports(PROJECT["smat.gait_analysis"])} <= {"exo_device.contract", "smat.spec"}


def test_gait_analysis_runs_without_the_simulator_or_torch():
    """In a fresh interpreter: import smat.gait_analysis, use it (filter, segment, metrics, lag, the exo policy over
    hip states), and look at what got imported."""
    code = """
import sys
import numpy as np
import smat.gait_analysis as ga
fs = 50.0
t = np.arange(0, 12, 1 / fs)
q = 0.4 * np.sin(2 * np.pi * t)
dq = ga.apply_velocity_filter(0.8 * np.pi * np.cos(2 * np.pi * t), fs, "zero-phase")
m = ga.torque_power_metrics(5 * dq, dq, q, fs)
assert m["n_cycles"] >= 10 and m["mpp"] > 0, m
assert abs(ga.phase_lag(q, np.roll(q, 5), fs) - 0.1) < 0.01
u = ga.run_exo_policy(lambda obs: np.zeros(2), q, q, dq, dq)
assert u.shape == (t.size, 2)
bad = [m for m in ("mujoco", "gymnasium", "torch", "smat_env", "evaluate") if m in sys.modules]
assert not bad, bad
"""
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
