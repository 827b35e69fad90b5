"""The recipe's budget, progress and hand-off checks (``SEED=n bash run_smat.sh recipe``; docs/recipe.md).

    python -m smat.recipe plan                  # the budget in steps per stage and the hours it expects
    python -m smat.recipe status OUT            # where a recipe run in OUT stands: steps per stage, ETA
    python -m smat.recipe picked OUT/stage1.pt  # exit 0 if the stage's rule picked its output, else 1 (says why)
    python -m smat.recipe compare OUT_A OUT_B   # two seeds' runs: the same recorded settings but the seed and
                                                # paths, each stage loaded from its own folder's previous one
    python -m smat.recipe slim OUT              # keep OUT's finished checkpoints without their optimizer state
                                                # (~2/3 of each file): --load works, --resume has nothing to do

The budgets are ``smat.train.PRESETS["recipe"]``'s ``total_timesteps`` (Stages 1-2 stop earlier, at their pick).
The hours come from the steps per second measured on the 2-vCPU development machine, one core per run
(``RATES_STEPS_PER_S``; docs/recipe.md says when and how): an estimate, printed as one.
"""

from __future__ import annotations

import sys
from pathlib import Path

from smat.train import PRESETS, CheckpointError, is_picked, load_checkpoint, save_checkpoint

# The recipe's runs in a run folder OUT: (label, checkpoint under OUT, stage preset it uses, the checkpoint under
# OUT it is loaded from: what its ``loaded_from`` must name; None: a fresh init)
RUNS = (("Stage 1", "stage1.pt", 1, None), ("Stage 2", "stage2.pt", 2, "stage1.pt"),
        ("Stage 3", "stage3.pt", 3, "stage2.pt"), ("Stage 4 SMAT", "stage4.pt", 4, "stage3.pt"),
        ("Stage 4 control (f)", "control_f/stage4.pt", 4, "stage3.pt"))
# steps/s of one run on one core of the 2-vCPU development machine, two runs side by side (docs/recipe.md)
RATES_STEPS_PER_S = {1: 1000.0, 2: 1000.0, 3: 900.0, 4: 800.0}
EVALUATION_S = 360.0  # the walk check, energetics, evaluate.py effect three times (N = 30; then +-1e-9 rad): 291 s
                      # for seed 3 on 2026-12-25, whose run had no energetics step yet (it takes ~16 s more)


def budget(stage: int) -> int:
    """The recipe's step budget of a stage (its preset's ``total_timesteps``)."""
    return int(PRESETS["recipe"][stage]["total_timesteps"])


def _progress(ckpt: dict, stage: int) -> tuple[int, bool, bool]:
    """(global_step, picked, finished) of a recipe checkpoint of ``stage``: finished = picked, or at the budget.
    Callers read it with ``smat.train.load_checkpoint`` (a corrupted file, or one of another stage, is a
    CheckpointError naming it)."""
    steps, picked = int(ckpt["global_step"]), is_picked(ckpt)
    return steps, picked, picked or steps >= budget(stage)


def plan() -> str:
    lines = ["the recipe's budget (--preset recipe; Stages 1-2 stop at the first walk check that meets every "
             "walking line, so they may use less):"]
    total_steps, total_s = 0, EVALUATION_S
    for label, _, stage, _ in RUNS:
        steps = budget(stage)
        total_s += steps / RATES_STEPS_PER_S[stage]
        if "control" not in label:
            total_steps += steps
        lines.append(f"  {label:<20} <= {steps:>10,} steps  ~{steps / RATES_STEPS_PER_S[stage] / 3600:.1f} h")
    lines.append(f"  Stages 1-4: <= {total_steps:,} steps; with the control (f) and the evaluation at most "
                 f"~{total_s / 3600:.1f} h on one core of the 2-vCPU development machine (an estimate)")
    return "\n".join(lines)


def status(out: Path) -> str:
    done_s, left_s, lines = 0.0, EVALUATION_S, []
    for label, rel, stage, _ in RUNS:
        path = out / rel
        steps, picked, finished = _progress(load_checkpoint(path, stage), stage) if path.exists() else (0, False, False)
        cap = budget(stage)
        rate = RATES_STEPS_PER_S[stage]
        if not finished:
            left_s += (cap - steps) / rate
        done_s += steps / rate
        state = "picked" if picked else "done" if finished else "running or not started"
        lines.append(f"  {label:<20} {steps:>10,} of <= {cap:,} steps ({state})")
    return (f"recipe in {out}: ~{done_s / 3600:.1f} h of training done, at most ~{left_s / 3600:.1f} h left "
            f"(estimate)\n" + "\n".join(lines))


def picked(path: Path) -> int:
    if not path.exists():
        print(f"{path}: no checkpoint", file=sys.stderr)
        return 1
    ckpt = load_checkpoint(path, (1, 2))  # the stages a rule picks
    steps, was_picked = int(ckpt["global_step"]), is_picked(ckpt)
    if was_picked:
        print(f"{path}: picked at {steps:,} steps")
        return 0
    print(f"{path}: NOT picked: no walk check met every walking line in {steps:,} steps (the recipe's budget); "
          f"the chain stops here. See its run folder's walk_checks.json and docs/recipe.md", file=sys.stderr)
    return 1


# Recorded arguments that say where a run wrote and how it was started, not how it trained
NOT_SETTINGS = ("seed", "save", "load", "run_dir", "run_name", "resume", "overwrite")


def read_folder(out: Path) -> dict[str, dict]:
    """The recipe checkpoints that exist in ``out``, by their path under it, each read by
    ``smat.train.load_checkpoint`` (a corrupted file, or one of another stage, is a CheckpointError naming it)."""
    return {rel: load_checkpoint(out / rel, stage) for _, rel, stage, _ in RUNS if (out / rel).exists()}


def chain_problems(out: Path, ckpts: dict[str, dict]) -> list[str]:
    """What is wrong with the hand-offs of the recipe runs ``ckpts`` (``read_folder(out)``): each run's
    ``loaded_from`` must name its folder's previous stage (``RUNS``) at that checkpoint's step, Stage 1 a fresh
    init; [] when all hold."""
    problems = []
    for _, rel, _, source in RUNS:
        if rel not in ckpts:
            continue
        path, got = out / rel, ckpts[rel].get("loaded_from")
        if source is None:
            if got is not None:
                problems.append(f"{path}: loaded from {got.get('path')}, not a fresh init")
            continue
        want = out / source
        if got is None:
            problems.append(f"{path}: records no checkpoint it was loaded from (expected {want})")
            continue
        named = Path(str(got.get("path")))
        if (named.name, named.parent.name) != (want.name, want.parent.name):
            problems.append(f"{path}: loaded from {named}, not {want}")
        elif source in ckpts and int(got.get("global_step", -1)) != int(ckpts[source]["global_step"]):
            problems.append(f"{path}: loaded {named} at {got.get('global_step')} steps, but {want} is at "
                            f"{int(ckpts[source]['global_step'])}")
    return problems


def settings_differences(out_a: Path, ckpts_a: dict[str, dict], out_b: Path, ckpts_b: dict[str, dict]) -> list[str]:
    """The recorded settings in which the runs of two recipe folders (``read_folder``) differ, but for
    ``NOT_SETTINGS`` (the seed and paths); a setting one run records and the other does not counts. [] when
    they are the same."""
    diffs = []
    for _, rel, _, _ in RUNS:
        if rel not in ckpts_a or rel not in ckpts_b:
            continue
        args_a, args_b = ckpts_a[rel].get("args") or {}, ckpts_b[rel].get("args") or {}
        for key in sorted((set(args_a) | set(args_b)) - set(NOT_SETTINGS)):
            va, vb = args_a.get(key, "<not recorded>"), args_b.get(key, "<not recorded>")
            if va != vb:
                diffs.append(f"{rel}: {key} is {va!r} in {out_a}, {vb!r} in {out_b}")
    return diffs


def compare(out_a: Path, out_b: Path) -> int:
    ckpts_a, ckpts_b = read_folder(out_a), read_folder(out_b)
    both = [rel for _, rel, _, _ in RUNS if rel in ckpts_a and rel in ckpts_b]
    problems = (chain_problems(out_a, ckpts_a) + chain_problems(out_b, ckpts_b)
                + settings_differences(out_a, ckpts_a, out_b, ckpts_b))
    for line in problems:
        print(line, file=sys.stderr)
    if problems:
        return 1
    print(f"{out_a} and {out_b}: {', '.join(both) or 'no run in both'}: the same recorded settings but the seed "
          f"and paths; each run loaded from its own folder's previous stage (Stage 1 from a fresh init)")
    return 0


def slim(out: Path) -> int:
    """Drop the optimizer state (Adam's moments, two thirds of a file) from the finished runs' checkpoints in
    ``out`` (picked, or at their stage's budget), each rewritten atomically: what a committed recipe folder keeps.
    --load starts the next stage from one as before (a new run has a fresh optimizer); --resume of one is refused
    (``smat.train.check_resume_args``) unless it has nothing left to do (picked, or at its budget: run again, the
    one command goes on to the evaluation). A run that is not finished is left whole, named, and the exit status
    is 1. Stage 4's kept copies (``stage4_<step>.pt``, from ``--keep-every``) are left as they are."""
    ckpts = read_folder(out)
    if not ckpts:
        raise CheckpointError(f"{out}: no recipe checkpoint here (expected {', '.join(r for _, r, _, _ in RUNS)})")
    unfinished = []
    for label, rel, stage, _ in RUNS:
        if rel not in ckpts:
            continue
        path, ckpt = out / rel, ckpts[rel]
        steps, _, finished = _progress(ckpt, stage)
        if not finished:
            unfinished.append(f"{path}: {label} at {steps:,} of <= {budget(stage):,} steps, not picked: not finished, "
                              f"left whole so that --resume can continue it")
            continue
        if ckpt["optimizer"] is None:
            print(f"{path}: kept without optimizer state already")
            continue
        before = path.stat().st_size
        save_checkpoint(path, dict(ckpt, optimizer=None))
        print(f"{path}: {label}, optimizer state dropped: {before / 1e6:.2f} -> {path.stat().st_size / 1e6:.2f} MB")
    for line in unfinished:
        print(line, file=sys.stderr)
    return 1 if unfinished else 0


def main(argv: list[str]) -> int:
    try:
        return _main(argv)
    except CheckpointError as exc:  # a corrupted checkpoint, or one of another stage: one line naming it
        print(exc, file=sys.stderr)
        return 1


def _main(argv: list[str]) -> int:
    if argv[:1] == ["plan"] and len(argv) == 1:
        print(plan())
        return 0
    if argv[:1] == ["status"] and len(argv) == 2:
        print(status(Path(argv[1])))
        return 0
    if argv[:1] == ["picked"] and len(argv) == 2:
        return picked(Path(argv[1]))
    if argv[:1] == ["compare"] and len(argv) == 3:
        return compare(Path(argv[1]), Path(argv[2]))
    if argv[:1] == ["slim"] and len(argv) == 2:
        return slim(Path(argv[1]))
    print(__doc__.strip().splitlines()[0] + "\nusage: python -m smat.recipe plan | status OUT | picked CHECKPOINT | "
          "compare OUT_A OUT_B | slim OUT", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
