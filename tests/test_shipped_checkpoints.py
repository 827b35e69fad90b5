"""The checkpoints shipped under checkpoints/ (README: a walking human, shipped): each loads with
``weights_only``, is the stage its name says, and its deterministic policy walks 1 s from five
reference-state starts without a fall (the env's own terminations off; a fall = pelvis below 0.70 m). Whether
it walks 10 s is the benchmark ``python bench/bench_train.py walks --checkpoint checkpoints/stage1.pt``."""

from pathlib import Path

import pytest
import torch

import smat_env
from conftest import ROOT

SHIPPED = sorted((ROOT / "checkpoints").glob("stage[1-4].pt"))


def test_a_stage1_checkpoint_is_shipped():
    assert ROOT / "checkpoints" / "stage1.pt" in SHIPPED


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_checkpoint_loads_and_walks_one_second(path: Path):
    import evaluate

    assert path.stat().st_size < 2_000_000  # one checkpoint per stage, each < 2 MB
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    assert ckpt["stage"] == int(path.stem[-1]) and ckpt["version"] == smat_env.CHECKPOINT_VERSION
    policy = evaluate.CheckpointPolicy(path)
    overrides = dict(policy.env_overrides, fall_height_m=0.0, max_joint_error_rad=1e9, min_mean_speed_m_s=0.0)
    for name in ("tau_max_nm", "exo_reward"):
        if policy.args.get(name) is not None:
            overrides[name] = policy.args[name]
    env = smat_env.SmatEnv(smat_env.stage_config(policy.stage, **overrides))
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        for step in range(int(round(1.0 / smat_env.CONTROL_DT_S))):
            obs, *_ = env.step(policy(obs))
            assert env.data.qpos[2] >= 0.70, f"{path.name}: seed {seed} fell after {step + 1} steps"


def test_each_shipped_stage_was_trained_from_the_shipped_stage_before():
    """The shipped checkpoints are one chain: Stage N+1 records (``loaded_from``) that it started from the shipped
    Stage N at that checkpoint's step, and a Stage 3 kept that human frozen (bitwise)."""
    def load(stage):
        return torch.load(ROOT / "checkpoints" / f"stage{stage}.pt", map_location="cpu", weights_only=True)

    stages = [int(p.stem[-1]) for p in SHIPPED]
    assert stages == list(range(1, len(stages) + 1)), stages  # no gap in the chain
    for stage in stages[1:]:
        ckpt, before = load(stage), load(stage - 1)
        source = ckpt.get("loaded_from") or {}
        assert source.get("stage") == stage - 1 and source.get("global_step") == before["global_step"], (stage, source)
        # the shipped Stage N itself, or the committed copy of it its run loaded (checkpoints/chain_seed1/...)
        shipped = ROOT / "checkpoints" / f"stage{stage - 1}.pt"
        assert (ROOT / source["path"]).read_bytes() == shipped.read_bytes(), (stage, source)
        if stage == 3:
            assert all(torch.equal(v, before["human"][k]) for k, v in ckpt["human"].items())


def _numbers_match(a, b, path="") -> list[str]:
    """Where two JSON trees differ: floats beyond a relative 1e-6, anything else unequal."""
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            return [f"{path}: keys {sorted(set(a) ^ set(b))}"]
        return [d for k in a for d in _numbers_match(a[k], b[k], f"{path}.{k}")]
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: {len(a)} items against {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _numbers_match(x, y, f"{path}[{i}]")]
    if isinstance(a, float) or isinstance(b, float):
        return [] if a == pytest.approx(b, rel=1e-6, abs=1e-9) else [f"{path}: {a} against {b}"]
    return [] if a == b else [f"{path}: {a!r} against {b!r}"]


def test_the_shipped_walking_sim_docs_are_what_the_code_produces(tmp_path, monkeypatch):
    """docs/walking_sim/ (the README quotes its numbers) is what its committed command writes today:
    `python evaluate.py sim --stage1 checkpoints/stage1.pt --stage2 checkpoints/stage2.pt --out-dir docs/walking_sim`
    rerun here into a temporary folder; every number equal (deterministic policies, named seeds)."""
    import json

    import evaluate

    monkeypatch.chdir(ROOT)  # the recorded checkpoint paths are relative to the repository
    assert evaluate.main(["sim", "--stage1", "checkpoints/stage1.pt", "--stage2", "checkpoints/stage2.pt",
                          "--out-dir", str(tmp_path)]) == 0
    fresh = json.loads((tmp_path / "sim_metrics.json").read_text())
    shipped = json.loads((ROOT / "docs" / "walking_sim" / "sim_metrics.json").read_text())
    problems = _numbers_match(fresh, shipped)
    assert not problems, "docs/walking_sim is stale (rerun its command):\n" + "\n".join(problems[:20])
