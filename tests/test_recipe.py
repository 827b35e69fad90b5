"""The from-zero recipe: the walking lines, the pick and effort-phase rule, the env's reward schedule, the stage
scripts' walk checks (a picked run is left alone by --resume, a resumed run stays in its effort phase), the
recipe's budget and its hand-off check (``python -m smat.recipe``)."""

import json

import numpy as np
import pytest
import torch
from conftest import TINY, load, run_script

import smat_env
from smat import recipe, walking
from smat.train import CHECKPOINT_VERSION, PRESETS


def result(walked=10, episodes=10, speed=1.25, activation=0.2, rmse=0.1):
    return dict(walked=walked, episodes=episodes, survived_s=10.0, speed_m_s=speed, activation=activation,
                rmse_rad=rmse, strikes_r=10.0, strikes_l=10.0, min_strikes=9.0, alternation=0.9)


@pytest.mark.parametrize("changes, met", [
    ({}, True),
    ({"walked": 9}, True), ({"walked": 8}, False),           # >= 90 % of the episodes walk
    ({"speed": 1.40}, True), ({"speed": 1.401}, False),      # 1.25 +- 0.15 m/s, edges included
    ({"speed": 1.10}, True), ({"speed": 1.099}, False),
    ({"activation": 0.25}, True), ({"activation": 0.251}, False),
    ({"rmse": 0.3}, True),                                   # RMSE is reported, not part of the rule
])
def test_the_walking_lines_and_their_marks(changes, met):
    assert walking.meets_walking_lines(result(**changes)) is met


def test_the_rule_picks_first_then_starts_the_effort_phase_once():
    pick = walking.new_pick_record(type("A", (), {"stop_when_walks": True, "walk_check_every": 256})())
    act = dict(has_effort_phase=True, stop_when_walks=True)
    assert walking.walk_check_action(pick, result(walked=5), **act) is None        # does not walk yet
    assert walking.walk_check_action(pick, result(activation=0.35), **act) == "effort_phase"  # walks, too costly
    pick["effort_phase_from_step"] = 1024
    assert walking.walk_check_action(pick, result(activation=0.35), **act) is None  # the phase begins once
    assert walking.walk_check_action(pick, result(), **act) == "pick"               # every line met
    no_stop = dict(has_effort_phase=False, stop_when_walks=False)
    assert walking.walk_check_action(pick, result(), **no_stop) is None             # checks only, no rule


def test_the_effort_phase_begins_by_its_step_walking_or_not():
    pick = walking.new_pick_record(type("A", (), {"stop_when_walks": True, "walk_check_every": 256})())
    act = dict(has_effort_phase=True, stop_when_walks=True, effort_phase_by_step=2048)
    assert walking.walk_check_action(pick, result(walked=5), step=1024, **act) is None   # before the step
    assert walking.walk_check_action(pick, result(walked=5), step=2048, **act) == "effort_phase"
    assert walking.walk_check_action(pick, result(walked=0), step=4096, **act) == "effort_phase"
    assert walking.walk_check_action(pick, result(), step=4096, **act) == "pick"          # the pick comes first
    off = dict(act, effort_phase_by_step=0)
    assert walking.walk_check_action(pick, result(walked=5), step=10**9, **off) is None  # 0: only once they walk
    no_phase = dict(act, has_effort_phase=False)
    assert walking.walk_check_action(pick, result(walked=5), step=4096, **no_phase) is None


def test_set_weights_changes_the_reward_from_the_next_step_and_names_a_bad_term():
    env = smat_env.SmatEnv(smat_env.stage_config(1))
    try:
        env.reset(seed=0)
        action = np.full(env.action_space.shape, 0.3)
        _, _, _, _, info = env.step(action)
        assert info["reward_weights"]["r_muscle"] == pytest.approx(0.01)  # Table I, Stage 1
        env.set_weights({"r_muscle": 2.0, "r_fwd": 1.5})
        _, reward, _, _, info = env.step(action)
        assert info["reward_weights"]["r_muscle"] == 2.0 and info["reward_weights"]["r_fwd"] == 1.5
        terms = info["reward_terms"]
        assert reward == pytest.approx(sum(info["reward_weights"][k] * terms[k] for k in terms))
        with pytest.raises(ValueError, match="unknown reward term"):
            env.set_weights({"r_walk": 1.0})
    finally:
        env.close()


def test_the_vector_env_sends_the_weights_to_its_workers():
    envs = smat_env.make_vec_env(1, 2, seed=0, num_workers=1)
    try:
        envs.reset(seed=0)
        envs.set_weights({"r_muscle": 2.0})
        _, _, _, _, infos = envs.step(np.full((2, envs.single_action_space.shape[0]), 0.3))
        assert np.all(infos["reward_weights"]["r_muscle"] == 2.0)
    finally:
        envs.close()


def test_walk_episodes_pads_a_human_only_action_and_counts_a_fall():
    calls = []

    def collapse(obs):  # no excitation: the human falls well within the second
        calls.append(obs["human"].shape)
        return np.zeros(smat_env.N_MUSCLES)

    r = smat_env.walk_episodes(collapse, 2, {}, episodes=2, seconds=1.0, seed=walking.PICK_STARTS_SEED)
    assert r["walked"] == 0 and r["episodes"] == 2 and r["survived_s"] < 1.0
    assert len(calls) > 0
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        smat_env.walk_episodes(collapse, 1, {}, episodes=0)


def test_stage1_walk_checks_are_recorded_and_a_picked_run_is_left_alone(tmp_path, capsys):
    common = [*TINY, "--run-dir", tmp_path / "runs", "--run-name", "s1", "--save", tmp_path / "s1.pt",
              "--walk-check-every", "1", "--walk-check-episodes", "1", "--stop-when-walks",
              "--effort-phase-weights", "r_muscle", "2.0", "--effort-phase-human-effort-coef", "0.2"]
    out = run_script("stage1_gait", *common, cwd=tmp_path)
    assert "walk check at 64 steps (starts 500..)" in out.stdout and "NOT picked" in out.stdout
    record = json.loads((tmp_path / "runs" / "s1" / "walk_checks.json").read_text())
    assert record["rule"] == walking.PICK_RULE and [c["step"] for c in record["walk_checks"]] == [64]
    assert record["picked_at_step"] is None and record["effort_phase_from_step"] is None
    assert load(tmp_path / "s1.pt")["pick"] == record

    # a run in its effort phase stays in it after --resume
    ckpt = torch.load(tmp_path / "s1.pt", map_location="cpu", weights_only=True)
    ckpt["pick"]["effort_phase_from_step"] = 64
    torch.save(ckpt, tmp_path / "s1.pt")
    out = run_script("stage1_gait", *common[:-1], "0.2", "--total-timesteps", "128", "--resume", cwd=tmp_path)
    assert "in the effort phase since 64 steps" in out.stdout and "human effort coefficient 0.2" in out.stdout

    # once the rule has picked, --resume trains no further
    ckpt = torch.load(tmp_path / "s1.pt", map_location="cpu", weights_only=True)
    ckpt["pick"]["picked_at_step"] = int(ckpt["global_step"])
    torch.save(ckpt, tmp_path / "s1.pt")
    out = run_script("stage1_gait", *common, "--total-timesteps", "256", "--resume", cwd=tmp_path)
    assert "nothing to do" in out.stdout
    assert load(tmp_path / "s1.pt")["global_step"] == ckpt["global_step"]
    assert recipe.main(["picked", str(tmp_path / "s1.pt")]) == 0

    # smat.recipe slim drops a finished run's optimizer state and leaves an unfinished one whole; --resume of the
    # picked copy still has nothing to do, of an unpicked one without the state is refused
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    (out_dir / "stage1.pt").write_bytes((tmp_path / "s1.pt").read_bytes())
    torch.save({**ckpt, "stage": 2, "pick": {**ckpt["pick"], "picked_at_step": None}}, out_dir / "stage2.pt")
    assert recipe.main(["slim", str(out_dir)]) == 1
    assert load(out_dir / "stage1.pt")["optimizer"] is None and load(out_dir / "stage2.pt")["optimizer"]
    assert (out_dir / "stage1.pt").stat().st_size < (tmp_path / "s1.pt").stat().st_size
    assert recipe.main(["slim", str(out_dir)]) == 1  # again: nothing more to drop, the unfinished one still named
    assert "kept without optimizer state already" in capsys.readouterr().out
    assert recipe.main(["slim", str(tmp_path / "typo")]) == 1  # a folder without recipe checkpoints is named
    assert f"{tmp_path / 'typo'}: no recipe checkpoint here" in capsys.readouterr().err
    slim_copy = [out_dir / "stage1.pt" if a == tmp_path / "s1.pt" else a for a in common]
    out = run_script("stage1_gait", *slim_copy, "--resume", cwd=tmp_path)
    assert "nothing to do" in out.stdout
    torch.save({**load(out_dir / "stage1.pt"), "pick": {**ckpt["pick"], "picked_at_step": None}}, tmp_path / "s1.pt")
    out = run_script("stage1_gait", *common, "--total-timesteps", "256", "--resume", cwd=tmp_path, check=False)
    assert out.returncode == 2 and "holds no optimizer state" in out.stderr and "(128 of 256)" in out.stderr
    before = (tmp_path / "s1.pt").read_bytes()  # at its budget it has nothing to train: let through, left alone
    out = run_script("stage1_gait", *common, "--total-timesteps", "128", "--resume", cwd=tmp_path)
    assert (tmp_path / "s1.pt").read_bytes() == before


def test_a_finished_stage3_kept_without_optimizer_state_is_left_alone_by_resume(chain, tmp_path):
    ckpt = load(chain / "stage3.pt")
    smat_env.save_checkpoint(tmp_path / "stage3.pt", {**ckpt, "optimizer": None})
    before = (tmp_path / "stage3.pt").read_bytes()
    args = [*TINY, "--run-dir", tmp_path / "runs", "--load", chain / "stage2.pt", "--save", tmp_path / "stage3.pt"]
    run_script("stage3_exo", *args, "--resume", cwd=tmp_path)
    assert (tmp_path / "stage3.pt").read_bytes() == before
    out = run_script("stage3_exo", *args, "--total-timesteps", "128", "--resume", cwd=tmp_path, check=False)
    assert out.returncode == 2 and "holds no optimizer state" in out.stderr


def test_the_recipe_flags_are_checked_before_any_work(tmp_path):
    out = run_script("stage1_gait", *TINY, "--save", tmp_path / "x.pt", "--stop-when-walks", cwd=tmp_path,
                     check=False)
    assert out.returncode == 2 and "give --walk-check-every too" in out.stderr
    out = run_script("stage1_gait", *TINY, "--save", tmp_path / "x.pt", "--walk-check-every", "1",
                     "--effort-phase-weights", "r_walk", "1", cwd=tmp_path, check=False)
    assert out.returncode == 2 and "--effort-phase-weights: unknown reward term(s) r_walk" in out.stderr
    out = run_script("stage1_gait", *TINY, "--save", tmp_path / "x.pt", "--walk-check-every", "1",
                     "--effort-phase-weights", "r_muscle", "2", "--effort-phase-by-step", "-1", cwd=tmp_path,
                     check=False)
    assert out.returncode == 2 and "--effort-phase-by-step must be >= 0" in out.stderr
    out = run_script("stage1_gait", *TINY, "--save", tmp_path / "x.pt", "--walk-check-every", "1",
                     "--effort-phase-by-step", "64", cwd=tmp_path, check=False)
    assert out.returncode == 2 and "give --effort-phase-weights or --effort-phase-human-effort-coef" in out.stderr


def test_the_effort_phase_begins_at_its_step_in_a_run(tmp_path):
    out = run_script("stage1_gait", *TINY, "--run-dir", tmp_path / "runs", "--run-name", "s1", "--save",
                     tmp_path / "s1.pt", "--walk-check-every", "1", "--walk-check-episodes", "1",
                     "--effort-phase-weights", "r_muscle", "2.0", "--effort-phase-by-step", "64", cwd=tmp_path)
    assert "effort phase from 64 steps: weights {'r_muscle': 2.0}" in out.stdout  # it does not walk; the step starts it
    ckpt = load(tmp_path / "s1.pt")
    assert ckpt["pick"]["effort_phase_from_step"] == 64 and ckpt["args"]["effort_phase_by_step"] == 64


def test_an_unpicked_stage_stops_the_chain_with_its_reason(chain, capsys):
    assert recipe.main(["picked", str(chain / "stage1.pt")]) == 1
    assert "NOT picked" in capsys.readouterr().err
    assert recipe.main(["picked", str(chain / "none.pt")]) == 1 and "no checkpoint" in capsys.readouterr().err
    assert recipe.main(["plan", "extra"]) == 2


def test_the_recipe_budget_is_under_the_goal_and_the_status_reads_a_run(chain):
    stages = sum(recipe.budget(s) for s in (1, 2, 3, 4))
    assert stages <= 15_000_000  # issue #39: Stages 1-4 <= 15 M steps per seed
    assert f"<= {stages:,} steps" in recipe.plan()
    # Stage 4 runs at the shipped seed's length, Stages 3-4 at Table II (the scripts' defaults otherwise)
    assert PRESETS["recipe"][4]["total_timesteps"] == 917_504
    assert set(PRESETS["recipe"][3]) == {"total_timesteps", "keep_every"}
    text = recipe.status(chain)
    assert "Stage 1" in text and "running or not started" in text


def _fake_recipe_folder(out, seed, *, extra=None):
    """A recipe folder's five checkpoints as ``smat.recipe.compare`` reads them: args, step, loaded_from."""
    steps = {"stage1.pt": 100, "stage2.pt": 30, "stage3.pt": 20, "stage4.pt": 10, "control_f/stage4.pt": 10}
    for _, rel, stage, source in recipe.RUNS:
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        args = {"seed": seed, "save": str(out / rel), "run_dir": str(out), "preset": "recipe", "lr": 1e-5,
                "exo_torque_scale": 0.0 if rel.startswith("control_f") else 1.0, **(extra or {})}
        src = None if source is None else {"path": str(out / source), "stage": 1, "global_step": steps[source]}
        parts = {k: {} for k in ("human", "exo", "critic", "normalizer", "optimizer")}
        torch.save({"version": CHECKPOINT_VERSION, "stage": stage, **parts, "args": args, "global_step": steps[rel],
                    "loaded_from": src}, out / rel)


def test_compare_says_two_seeds_ran_the_same_recipe_and_names_what_differs(tmp_path, capsys):
    a, b = tmp_path / "seed2", tmp_path / "seed3"
    _fake_recipe_folder(a, 2)
    _fake_recipe_folder(b, 3)
    assert recipe.main(["compare", str(a), str(b)]) == 0                  # seeds and paths differ, nothing else
    assert "the same recorded settings but the seed and paths" in capsys.readouterr().out
    _fake_recipe_folder(b, 3, extra={"lr": 2e-5, "effort_phase_by_step": 64})
    assert recipe.main(["compare", str(a), str(b)]) == 1
    err = capsys.readouterr().err
    assert "lr is 1e-05 in" in err and "effort_phase_by_step is '<not recorded>'" in err
    # a stage loaded from another folder, or from another copy of its source, is named
    _fake_recipe_folder(b, 3)
    ckpt = torch.load(b / "stage3.pt", weights_only=True)
    torch.save({**ckpt, "loaded_from": {"path": str(a / "stage2.pt"), "stage": 2, "global_step": 30}}, b / "stage3.pt")
    ckpt = torch.load(b / "stage4.pt", weights_only=True)
    torch.save({**ckpt, "loaded_from": {**ckpt["loaded_from"], "global_step": 7}}, b / "stage4.pt")
    assert recipe.main(["compare", str(a), str(b)]) == 1
    err = capsys.readouterr().err
    assert f"stage3.pt: loaded from {a / 'stage2.pt'}, not {b / 'stage2.pt'}" in err
    assert "stage4.pt: loaded" in err and "at 7 steps, but" in err and "is at 20" in err
    # a file that is not a checkpoint, or one of another stage, is one line naming it
    (b / "stage2.pt").write_bytes(b"not a checkpoint")
    assert recipe.main(["compare", str(a), str(b)]) == 1
    assert f"{b / 'stage2.pt'}: cannot read the checkpoint" in capsys.readouterr().err
    (a / "stage3.pt").write_bytes((a / "stage4.pt").read_bytes())
    assert recipe.main(["compare", str(a), str(b)]) == 1
    assert "this is a Stage 4 checkpoint; expected a Stage 3" in capsys.readouterr().err
    assert recipe.main(["picked", str(b / "stage2.pt")]) == 1                # picked and status read it the same way
    assert f"{b / 'stage2.pt'}: cannot read the checkpoint" in capsys.readouterr().err
    assert recipe.main(["status", str(a)]) == 1
    assert "this is a Stage 4 checkpoint; expected a Stage 3" in capsys.readouterr().err
