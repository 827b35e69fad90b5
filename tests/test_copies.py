"""The stage scripts' deliberate copies. Each stage script is self-contained (cleanRL style), so what two of them
share is copied, not imported; this guard keeps the copies from drifting apart.

What is compared is found by parsing the files (nothing is run or imported), so a newly copied definition is
guarded without editing this file:
  * every name defined in two or more stage scripts: at top level (function, class, assignment), or as a helper
    defined in the ``if __name__ == "__main__":`` block (named ``__main__.<name>`` here, e.g. ``to_torch``);
  * every top-level name a stage script shares with a project module: one at the repository root or in one of the
    two packages, smat/ and exo_device/ (smat/nets.py holds the networks; tests/test_nets.py also checks which
    networks each script holds).
Copies must be the same source lines (comments and decorators included, indentation of a ``__main__`` helper
aside), docstrings included, with two small, explicit exceptions:
  * DIFFER_BY_DESIGN: names that are each stage's own (not compared at all);
  * DOCSTRING_MAY_DIFFER: names whose docstring names that stage's own example; their code is still compared.
Both lists must stay needed: an entry whose copies no longer differ, or that no two files share, fails the test."""

import ast
import difflib
import functools
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
STAGE_SCRIPTS = ("stage1_gait.py", "stage2_mass.py", "stage3_exo.py", "stage4_coadapt.py")
MAIN = "__main__."  # prefix of a helper defined in the script's `if __name__ == "__main__":` block

DIFFER_BY_DESIGN = {
    "STAGE": "each script's own stage number",
    "Args": "each stage's own command-line options and Table II hyperparameters (bench_env/deploy_exo: their own)",
    "__main__.save_checkpoint": "saves what the stage trains: no pi_e in Stages 1-2, pi_e in 3, also the widened "
                                "pi_h's exo-torque normaliser in 4",
}
DOCSTRING_MAY_DIFFER = {
    "revive_constant_critic_inputs": "the docstring names the input that stage revives (the exo-attached flag in "
                                     "Stage 2, the exo commands or tau_max in Stages 3-4)",
}
# Found today; listed only so that a discovery that silently finds nothing fails (a new copy needs no entry here).
KNOWN_SHARED = {"layer_init", "HumanActor", "ExoActor", "Critic", "RunningMeanStd", "compute_gae", "average_gradients",
                "global_mean", "broadcast_parameters", "revive_constant_critic_inputs", "__main__.to_torch"}
DOCSTRING_MARK = '"""<docstring>"""'


class Copy:
    """One definition of a name in one file: its full text, and its text with its own docstring replaced by a mark."""

    def __init__(self, text: str, code: str):
        self.text, self.code = text, code


def _is_main_guard(node: ast.stmt) -> bool:
    return isinstance(node, ast.If) and ast.unparse(node.test) == "__name__ == '__main__'"


def _assigned_names(node: ast.stmt) -> list[str]:
    targets = node.targets if isinstance(node, ast.Assign) else [node.target]
    names = []
    for target in targets:
        elts = target.elts if isinstance(target, (ast.Tuple, ast.List)) else [target]
        names += [e.id for e in elts if isinstance(e, ast.Name)]
    return names


def _slice(line: str, start: int | None = None, end: int | None = None) -> str:
    """ast's column offsets count UTF-8 bytes."""
    return line.encode()[start:end].decode()


def _copy(lines: list[str], node: ast.stmt) -> Copy:
    first = min([node.lineno] + [d.lineno for d in getattr(node, "decorator_list", [])])
    text = lines[first - 1:node.end_lineno]
    code = list(text)
    body = getattr(node, "body", None)
    if (isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and body
            and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)):
        doc = body[0]
        a, b = doc.lineno - first, doc.end_lineno - first
        code[a:b + 1] = [_slice(text[a], end=doc.col_offset) + DOCSTRING_MARK
                         + _slice(text[b], start=doc.end_col_offset)]
    return Copy(textwrap.dedent("\n".join(text)), textwrap.dedent("\n".join(code)))


@functools.cache  # the same sources are parsed by every test; callers only read the result
def definitions(source: str, main_helpers: bool = True) -> dict[str, Copy]:
    """Every name the source defines at top level, and (main_helpers) every function or class defined in its
    `if __name__ == "__main__":` block, as ``__main__.<name>``. A name defined twice counts as all its texts."""
    lines = source.splitlines()
    found: dict[str, list[Copy]] = {}

    def visit(stmts: list[ast.stmt], prefix: str) -> None:
        for node in stmts:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                found.setdefault(prefix + node.name, []).append(_copy(lines, node))
            elif isinstance(node, (ast.Assign, ast.AnnAssign)):
                if not prefix:  # the __main__ block's assignments are the training run itself, not copies
                    for name in _assigned_names(node):
                        found.setdefault(name, []).append(_copy(lines, node))
            elif _is_main_guard(node) and not prefix:
                if main_helpers:
                    visit(node.body, MAIN)
            else:  # a definition under a top-level if/try/with, or one inside the __main__ block's loops
                for field in ("body", "orelse", "finalbody"):
                    visit(getattr(node, field, []), prefix)
                for handler in getattr(node, "handlers", []) + getattr(node, "cases", []):
                    visit(handler.body, prefix)

    visit(ast.parse(source).body, "")
    return {name: Copy("\n\n".join(c.text for c in copies), "\n\n".join(c.code for c in copies))
            for name, copies in found.items()}


PACKAGES = ("smat", "exo_device")


def read_sources() -> tuple[dict[str, str], dict[str, str]]:
    """(the stage scripts' sources, the project modules' sources: the root's and the packages'), by path from the
    repository root (``smat_env.py``, ``smat/nets.py``)."""
    scripts = {name: (ROOT / name).read_text() for name in STAGE_SCRIPTS}
    paths = sorted(ROOT.glob("*.py")) + [p for pkg in PACKAGES for p in sorted((ROOT / pkg).glob("*.py"))]
    modules = {p.relative_to(ROOT).as_posix(): p.read_text() for p in paths if p.name not in STAGE_SCRIPTS}
    assert "smat/nets.py" in modules and "exo_device/contract.py" in modules, sorted(modules)
    return scripts, modules


def shared_names(scripts: dict[str, str]) -> dict[str, dict[str, Copy]]:
    """Each name two or more stage scripts define: {name: {script: its copy}}."""
    by_name: dict[str, dict[str, Copy]] = {}
    for script, source in scripts.items():
        for name, copy in definitions(source).items():
            by_name.setdefault(name, {})[script] = copy
    return {name: copies for name, copies in by_name.items() if len(copies) > 1}


def _compared(name: str, copy: Copy) -> str:
    return copy.code if name in DOCSTRING_MAY_DIFFER else copy.text


def _diff(name: str, a: str, a_text: str, b: str, b_text: str) -> str:
    diff = difflib.unified_diff(a_text.splitlines(), b_text.splitlines(), a, b, lineterm="")
    return f"{name}: {b} differs from {a}:\n" + "\n".join(diff)


def copy_differences(scripts: dict[str, str], modules: dict[str, str] | None = None) -> list[str]:
    """Every copy that differs from the first stage script's (or a module's from a stage script's), as a diff."""
    problems = []
    shared = shared_names(scripts)
    for name, copies in sorted(shared.items()):
        if name in DIFFER_BY_DESIGN:
            continue
        (first, reference), *others = copies.items()
        problems += [_diff(name, first, _compared(name, reference), script, _compared(name, copy))
                     for script, copy in others if _compared(name, copy) != _compared(name, reference)]
    script_defs = {script: definitions(source) for script, source in scripts.items()}
    for module, source in sorted((modules or {}).items()):
        for name, copy in definitions(source, main_helpers=False).items():
            if name in DIFFER_BY_DESIGN:
                continue
            for script, defs in script_defs.items():
                if name in defs and _compared(name, defs[name]) != _compared(name, copy):
                    problems.append(_diff(name, script, _compared(name, defs[name]), module, _compared(name, copy)))
    return problems


def test_every_shared_definition_is_the_same_in_every_copy():
    scripts, modules = read_sources()
    problems = copy_differences(scripts, modules)
    assert not problems, ("copies differ (align them, or if they differ by design list the name in DIFFER_BY_DESIGN "
                          "or DOCSTRING_MAY_DIFFER with its reason):\n\n" + "\n\n".join(problems))


def test_the_discovery_finds_the_copies_known_today():
    scripts, _ = read_sources()
    shared = shared_names(scripts)
    assert KNOWN_SHARED <= set(shared), f"not found in two or more stage scripts: {KNOWN_SHARED - set(shared)}"
    assert set(shared["compute_gae"]) == set(STAGE_SCRIPTS)


def test_every_allow_list_entry_is_still_needed():
    scripts, _ = read_sources()
    shared = shared_names(scripts)
    assert not set(DIFFER_BY_DESIGN) & set(DOCSTRING_MAY_DIFFER)
    for name in DIFFER_BY_DESIGN:
        assert name in shared, f"{name} is no longer in two or more stage scripts: remove it from DIFFER_BY_DESIGN"
        assert len({c.text for c in shared[name].values()}) > 1, \
            f"{name}'s copies agree: remove it from DIFFER_BY_DESIGN"
    for name in DOCSTRING_MAY_DIFFER:
        assert name in shared, f"{name} is no longer in two or more stage scripts: remove it from DOCSTRING_MAY_DIFFER"
        assert len({c.text for c in shared[name].values()}) > 1, \
            f"{name}'s docstrings agree: remove it from DOCSTRING_MAY_DIFFER"


def test_a_docstring_is_masked_only_where_it_stands():
    source = 'def f(x):\n    """One.\n\n    Two."""  # why\n    return x  # "quoted"\n'
    copy = definitions(source)["f"]
    assert copy.text == source.rstrip("\n")
    assert copy.code == f'def f(x):\n    {DOCSTRING_MARK}  # why\n    return x  # "quoted"'
    nested = definitions('import os\nif __name__ == "__main__":\n    n = 1\n    @staticmethod\n    def g():\n'
                         '        return n\n    for _ in range(2):\n        class C:\n            pass\n')
    assert set(nested) == {"__main__.g", "__main__.C"} and nested["__main__.g"].text.startswith("@staticmethod\ndef g")


def _edited(sources: dict[str, str], file: str, old: str, new: str) -> dict[str, str]:
    assert sources[file].count(old) == 1, f"{old!r} is not once in {file}"
    return {**sources, file: sources[file].replace(old, new)}


# A scratch edit of one copy (in memory: the files are not touched) must be reported, naming the copy and the file.
DRIFTS = {
    "a changed line in compute_gae": ("stage3_exo.py", "lastgaelam = delta + gamma * gae_lambda *",
                                      "lastgaelam = delta + gae_lambda *", "compute_gae: stage3_exo.py differs"),
    "a changed docstring in compute_gae": ("stage4_coadapt.py", "Advantages and returns for a (T, N) rollout.",
                                           "Advantages and returns.", "compute_gae: stage4_coadapt.py differs"),
    "a changed comment in a torchrun helper": ("stage2_mass.py", "dist.all_reduce(p.grad)\n",
                                               "dist.all_reduce(p.grad)  # sum\n",
                                               "average_gradients: stage2_mass.py differs"),
    "a changed line in revive_constant_critic_inputs": ("stage3_exo.py", "critic_rms.var[constant] = 1.0",
                                                        "critic_rms.var[constant] = 2.0",
                                                        "revive_constant_critic_inputs: stage3_exo.py differs"),
    "a __main__ helper": ("stage2_mass.py", "return torch.as_tensor(x, device=device)",
                          "return torch.as_tensor(x, device=device, dtype=torch.float32)",
                          "__main__.to_torch: stage2_mass.py differs"),
    "a decorator on a network": ("stage1_gait.py", "class Critic(nn.Module):",
                                 "@torch.no_grad()\nclass Critic(nn.Module):",
                                 "Critic: stage2_mass.py differs from stage1_gait.py"),
    "a new copy that drifted": ("stage4_coadapt.py", "return x + 1", "return x + 2",
                                "new_helper: stage4_coadapt.py differs"),
    "a network in smat/nets.py": ("smat/nets.py", "self.var = torch.ones(shape, dtype=torch.float64, device=device)",
                                  "self.var = torch.ones(shape, dtype=torch.float32, device=device)",
                                  "RunningMeanStd: smat/nets.py differs"),
}


@pytest.mark.parametrize("drift", sorted(DRIFTS))
def test_a_drifted_copy_is_reported(drift):
    file, old, new, message = DRIFTS[drift]
    scripts, modules = read_sources()
    before = copy_differences(scripts, modules)  # [] unless the files drifted (then the first test says so)
    if drift == "a new copy that drifted":  # a helper no list names, first copied alike into two scripts
        for script in ("stage3_exo.py", "stage4_coadapt.py"):
            scripts = _edited(scripts, script, "\nif __name__ == \"__main__\":",
                              "\ndef new_helper(x):\n    return x + 1\n\n\nif __name__ == \"__main__\":")
        assert copy_differences(scripts, modules) == before
        assert set(shared_names(scripts)["new_helper"]) == {"stage3_exo.py", "stage4_coadapt.py"}
    if file in scripts:
        scripts = _edited(scripts, file, old, new)
    else:
        modules = _edited(modules, file, old, new)
    problems = [p for p in copy_differences(scripts, modules) if p not in before]
    name = message.split(":")[0]
    assert any(message in p for p in problems) and all(p.startswith(name + ":") for p in problems), \
        "\n\n".join(problems)


def test_a_docstring_allowed_to_differ_is_not_reported():
    scripts, modules = read_sources()
    edited = _edited(scripts, "stage4_coadapt.py", "e.g. the exo commands", "e.g. the commands")
    assert copy_differences(edited, modules) == copy_differences(scripts, modules)
