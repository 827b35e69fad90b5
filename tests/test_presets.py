"""Tests of the learning switches and the ``--preset`` mechanism: each switch's default leaves the paper's
behaviour bitwise unchanged and its value reaches the env or the loss; presets resolve, record and refuse as
the README says; --save is not silently replaced; a resumed run continues its progress.csv; one signal sent
to the whole process group counts once."""

import csv
import os
import signal
import subprocess
import sys
import time

import mujoco
import numpy as np
import pytest
import torch
import tyro

import smat_env
from conftest import ROOT, TINY, load, run_python, run_script


# ---- the switches in the env --------------------------------------------------------------------------
def test_clip_map_is_the_envs_own_clipping():
    """--human-excitation clip (the default) hands the env exactly what its own clipping would: bitwise."""
    rng = np.random.default_rng(0)
    actions = rng.normal(0.25, 0.6, (30, smat_env.N_MUSCLES)).astype(np.float32)  # many outside [0, 1]
    assert (actions < 0).any() and (actions > 1).any()
    runs = []
    for mapped in (False, True):
        env = smat_env.make_env(1)
        env.reset(seed=3)
        qpos = []
        for a in actions:
            a_env = smat_env.muscle_excitation(torch.as_tensor(a), "clip").numpy() if mapped else a
            env.step(a_env)
            qpos.append(env.data.qpos.copy())
        runs.append(np.array(qpos))
    assert np.array_equal(runs[0], runs[1])


def test_sigmoid_map_is_myosuites_and_inverts():
    a = torch.linspace(-1.5, 2.5, 101)  # wider than any trained mean; float32 rounds to 1 beyond ~3.8
    e = smat_env.muscle_excitation(a, "sigmoid")
    assert torch.allclose(e, 1 / (1 + torch.exp(-5 * (a - 0.5))))
    assert (e > 0).all() and (e < 1).all()  # nothing clips
    for target in (0.01, 0.25, 0.5, 0.9):
        b = smat_env.action_for_excitation(target, "sigmoid")
        assert smat_env.muscle_excitation(torch.tensor(b), "sigmoid").item() == pytest.approx(target, rel=1e-6)
    assert smat_env.action_for_excitation(0.25, "clip") == 0.25
    with pytest.raises(ValueError, match="human_excitation must be one of"):
        smat_env.muscle_excitation(a, "tanh")


def test_qvel_kernel_reaches_the_reward():
    for k in (8.0, 1.0):
        env = smat_env.make_env(1, qvel_kernel=k)
        env.reset(seed=0)
        _, _, _, _, info = env.step(np.full(smat_env.N_MUSCLES, 0.25))
        q, dq = env._imitation_coords()
        _, dq_ref = env.reference.lookup(env.phase)
        expected = smat_env.CONTROL_DT_S * float(env.w_qvel @ np.exp(-k * (dq - env.rho * dq_ref) ** 2))
        assert info["reward_terms"]["r_qvel"] == pytest.approx(expected, rel=1e-12)
    assert smat_env.stage_config(1).qvel_kernel == 8.0  # the paper's kernel by default
    with pytest.raises(ValueError, match="qvel_kernel must be positive"):
        smat_env.stage_config(1, qvel_kernel=0.0)


def _crossed_legs(model):
    """A pose whose legs intersect: both hips adducted across the midline (the model's hip_adduction_r and
    hip_adduction_l move the knees the same way in the world: opposite signs bring them together)."""
    data = mujoco.MjData(model)
    for side, angle in (("r", 0.45), ("l", -0.45)):
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"hip_adduction_{side}")
        data.qpos[model.jnt_qposadr[j]] = angle
    data.qpos[2] = 1.2  # in the air: no floor contacts
    mujoco.mj_forward(model, data)
    return data


def _leg_contacts(model, data):
    legs = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b) for s in "rl"
            for b in (f"femur_{s}", f"tibia_{s}", f"talus_{s}", f"calcn_{s}", f"toes_{s}")}
    return sum(1 for c in data.contact[:data.ncon]
               if model.geom_bodyid[c.geom1] in legs and model.geom_bodyid[c.geom2] in legs)


def test_leg_self_collision_switch():
    on = smat_env.cached_model(False)
    assert smat_env.make_env(1).model is on  # the default is the model as shipped: same object, same physics
    off = smat_env.make_env(1, leg_self_collision=0).model
    assert on.npair == 25 and off.npair == 0
    assert _leg_contacts(on, _crossed_legs(on)) > 0
    assert _leg_contacts(off, _crossed_legs(off)) == 0
    # the feet still stand on the floor
    env = smat_env.make_env(1, leg_self_collision=0)
    env.reset(seed=0)
    floor = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    touched = 0
    for _ in range(10):
        env.step(np.full(smat_env.N_MUSCLES, 0.25))
        touched += sum(1 for c in env.data.contact[:env.data.ncon] if floor in (c.geom1, c.geom2))
    assert touched > 0
    with pytest.raises(ValueError, match="leg_self_collision must be 0 or 1"):
        smat_env.stage_config(1, leg_self_collision=2)


# ---- presets ------------------------------------------------------------------------------------------
def test_preset_fills_defaults_and_flags_override(monkeypatch, tmp_path):
    import stage1_gait

    monkeypatch.chdir(tmp_path)  # the default --save stage1.pt must not exist for check_training_args

    paper = smat_env.preset_args(stage1_gait.Args, 1, [])
    assert paper == stage1_gait.Args()
    fast = smat_env.preset_args(stage1_gait.Args, 1, ["--preset", "fast"])
    assert fast.preset == "fast" and fast.human_excitation == "sigmoid" and fast.lr_schedule == "adaptive"
    assert fast.num_steps == 32 and fast.target_kl is None and fast.env == {}  # dicts: merged later
    args = tyro.cli(stage1_gait.Args, default=fast, args=["--preset", "fast", "--num-steps", "64",
                                                          "--env", "min_mean_speed_m_s", "0"])
    assert args.num_steps == 64 and args.human_excitation == "sigmoid"
    smat_env.check_training_args(args, 1)
    assert args.weights == {"r_muscle": 0.5}
    # --env entries merge into the preset's, key by key
    assert args.env == {**smat_env.PRESETS["fast"][1]["env"], "min_mean_speed_m_s": 0.0}
    assert "preset fast (" in smat_env.preset_summary(args, stage1_gait.Args)


def test_unknown_preset_is_one_error_line(tmp_path):
    out = run_script("stage1_gait", *TINY, "--preset", "fastest", cwd=tmp_path, check=False)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1, out.stderr
    assert lines[0].startswith("error: --preset") and "paper, fast" in lines[0]


@pytest.fixture(scope="module")
def fast_chain(tmp_path_factory):
    d = tmp_path_factory.mktemp("fast")
    common = ["--preset", "fast", *TINY, "--run-dir", d / "runs"]
    out = run_script("stage1_gait", *common, "--save", d / "stage1.pt", cwd=d)
    assert "preset fast (" in out.stdout.splitlines()[0]
    run_script("stage2_mass", *common, "--load", d / "stage1.pt", "--save", d / "stage2.pt", cwd=d)
    run_script("stage3_exo", *common, "--load", d / "stage2.pt", "--save", d / "stage3.pt", cwd=d)
    run_script("stage4_coadapt", *common, "--load", d / "stage3.pt", "--save", d / "stage4.pt", cwd=d)
    return d


def test_fast_chain_records_and_hands_over_the_excitation_map(fast_chain):
    lo, hi = smat_env.PRESETS["fast"][1]["human_log_std_min"], smat_env.PRESETS["fast"][1]["human_log_std_max"]
    for stage in (1, 2, 3, 4):
        ckpt = load(fast_chain / f"stage{stage}.pt")
        a = ckpt["args"]
        assert a["preset"] == "fast" and a["human_excitation"] == "sigmoid" and a["lr_schedule"] == "adaptive"
        assert a["env"]["leg_self_collision"] == 0 and a["env"]["qvel_kernel"] == 1.0
        log_std = ckpt["human"]["log_std"]
        assert (log_std >= lo - 1e-6).all() and (log_std <= hi + 1e-6).all()
        assert torch.is_tensor(ckpt["rng"]["torch"])
    s1 = load(fast_chain / "stage1.pt")
    # pi_h's initial output bias is the sigmoid's action for the initial mean excitation 0.25 (one iteration
    # of 64 samples moves it by a few learning rates at most)
    bias = s1["human"]["mean_net.4.bias"]
    assert torch.allclose(bias, torch.full_like(bias, smat_env.action_for_excitation(0.25, "sigmoid")), atol=0.05)


def test_a_paper_stage_inherits_the_loaded_checkpoints_env_settings(fast_chain, tmp_path):
    """A fast-preset Stage 2 loaded by a paper-preset Stage 3 runs in the Stage 2 physics (no leg-against-leg
    contacts, r_qvel kernel 1), not the paper preset's; an explicit --env that differs is one error line."""
    run_script("stage3_exo", *TINY, "--load", fast_chain / "stage2.pt", "--save", tmp_path / "s3.pt",
               "--run-dir", tmp_path / "runs", cwd=tmp_path)
    env = load(tmp_path / "s3.pt")["args"]["env"]
    assert env["leg_self_collision"] == 0 and env["qvel_kernel"] == 1.0
    assert set(smat_env.INHERITED_ENV_SETTINGS) == {"leg_self_collision", "max_joint_error_rad", "qvel_kernel"}
    out = run_script("stage3_exo", *TINY, "--load", fast_chain / "stage2.pt", "--save", tmp_path / "s3b.pt",
                     "--env", "qvel_kernel", "8", "--run-dir", tmp_path / "runs", cwd=tmp_path, check=False)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    assert "was trained with qvel_kernel 1" in lines[0] and out.stdout == "", out.stdout  # no banner before it


def test_repeated_env_and_weights_flags_merge():
    m = smat_env.merge_dict_flags
    assert m(["--env", "a", "1", "--seed", "2", "--env", "b", "2", "--weights", "r_exo", "0", "--env", "c", "-3"]) == \
        ["--env", "a", "1", "b", "2", "c", "-3", "--seed", "2", "--weights", "r_exo", "0"]
    assert m(["--env", "a", "1", "--env", "a", "1.0"]) == ["--env", "a", "1", "a", "1.0"]  # the same value: fine
    for twice in (["--env", "a", "1", "--env", "a", "2"], ["--env", "a", "1", "a", "2"]):
        with pytest.raises(SystemExit):
            m(twice)


@pytest.mark.parametrize("name", ["tau_max_nm", "exo_torque_scale"])
def test_an_env_setting_with_its_own_flag_is_one_error_line(tmp_path, name):
    """--env tau_max_nm / exo_torque_scale in Stage 4 would reach the env twice (its own flag too): refused."""
    proc = run_script("stage4_coadapt", *TINY, "--env", name, "0", "--save", tmp_path / "s.pt", "--run-dir",
                      tmp_path / "runs", cwd=tmp_path, check=False)
    flag = "--" + name.replace("_", "-")
    assert proc.returncode == 2 and proc.stderr.strip().splitlines() == [
        f"error: --env {name}: this stage sets it with its own flag {flag}; give that instead"], proc.stderr


def test_adaptive_learning_rate_moves(fast_chain):
    rows = list(csv.DictReader(open(next((fast_chain / "runs").glob("stage1_gait*/progress.csv")))))
    assert float(rows[-1]["charts/learning_rate"]) != pytest.approx(3e-4)  # x1.5 or /1.5 steps were taken


def test_a_different_excitation_map_than_the_checkpoints_is_refused(fast_chain, tmp_path):
    out = run_script("stage2_mass", *TINY, "--load", fast_chain / "stage1.pt", "--human-excitation", "clip",
                     "--save", tmp_path / "s2.pt", cwd=tmp_path, check=False)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    assert "trained with --human-excitation sigmoid" in lines[0]


def test_deterministic_policy_uses_the_checkpoints_map(fast_chain):
    import evaluate

    policy = evaluate.CheckpointPolicy(fast_chain / "stage1.pt")
    assert policy.human_excitation == "sigmoid"
    assert policy.env_overrides["leg_self_collision"] == 0  # evaluated in the env it was trained in
    env = smat_env.make_env(1, **policy.env_overrides)
    obs, _ = env.reset(seed=0)
    a = policy(obs)
    with torch.no_grad():
        h = policy.human_rms.normalize(torch.as_tensor(obs["human"][None]))
        mean = policy.human.mean_net(h)[0].double()
    np.testing.assert_allclose(a, torch.sigmoid(5 * (mean - 0.5)).numpy(), rtol=1e-6)
    assert ((a > 0) & (a < 1)).all()


def test_resume_with_another_preset_is_refused(fast_chain, tmp_path):
    save = tmp_path / "stage1.pt"
    save.write_bytes((fast_chain / "stage1.pt").read_bytes())
    out = run_script("stage1_gait", *TINY, "--save", save, "--resume", "--total-timesteps", "128", cwd=tmp_path,
                     check=False)
    assert out.returncode == 2 and "trained with --preset fast" in out.stderr, out.stderr


def test_walks_benchmark_reports_the_goal(fast_chain):
    out = run_python(ROOT / "bench/bench_train.py", "walks", "--checkpoint", fast_chain / "stage1.pt", "--episodes",
                     "2", "--seconds", "0.4", cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert "walk 0.4 s without falling:" in out.stdout and "heel strikes r" in out.stdout
    assert "walking goal (Stages 1-2): episodes walking the whole time >= 90 %" in out.stdout


# ---- --save, --resume and signals -----------------------------------------------------------------------
def test_an_existing_checkpoint_is_not_replaced_silently(tmp_path):
    common = [*TINY, "--run-dir", tmp_path / "runs", "--save", tmp_path / "stage1.pt"]
    run_script("stage1_gait", *common, cwd=tmp_path)
    before = (tmp_path / "stage1.pt").read_bytes()
    out = run_script("stage1_gait", *common, cwd=tmp_path, check=False)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1, out.stderr
    assert "exists" in lines[0] and "--resume" in lines[0] and "--overwrite" in lines[0]
    assert (tmp_path / "stage1.pt").read_bytes() == before
    run_script("stage1_gait", *common, "--overwrite", cwd=tmp_path)
    for script, load_from in (("stage2_mass", "stage1.pt"), ("stage3_exo", "stage2.pt"),
                              ("stage4_coadapt", "stage3.pt")):
        save = tmp_path / load_from.replace(load_from[5], str(int(load_from[5]) + 1))
        args = [*TINY, "--run-dir", tmp_path / "runs", "--load", tmp_path / load_from, "--save", save]
        run_script(script, *args, cwd=tmp_path)
        again = run_script(script, *args, cwd=tmp_path, check=False)
        assert again.returncode == 2 and "--overwrite" in again.stderr, (script, again.stderr)


def test_resumed_run_continues_its_progress_csv(tmp_path):
    common = ["--num-envs", "2", "--num-steps", "32", "--env-workers", "0", "--no-learning-curve", "--run-dir",
              tmp_path / "runs", "--save", tmp_path / "stage1.pt", "--run-name", "long"]
    run_script("stage1_gait", *common, "--total-timesteps", "128", cwd=tmp_path)
    run_script("stage1_gait", *common[:-2], "--total-timesteps", "192", "--resume", cwd=tmp_path)  # name from ckpt
    steps = [int(r["global_step"]) for r in csv.DictReader(open(tmp_path / "runs" / "long" / "progress.csv"))]
    assert steps == [64, 128, 192]
    assert load(tmp_path / "stage1.pt")["args"]["run_name"] == "long"


def test_a_repeated_signal_within_the_window_counts_once():
    stop = smat_env.StopRequest()
    try:
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGINT)  # the same request, delivered to the process group as well
        assert stop.requested and stop.name == "SIGINT"
        stop.resume_hint = "x.pt holds 64 steps; continue with --resume"
        time.sleep(stop.REPEAT_WINDOW_S + 0.1)
        with pytest.raises(SystemExit) as exc:
            os.kill(os.getpid(), signal.SIGINT)  # a real second Ctrl-C
        assert exc.value.code == 130
    finally:
        stop.restore()


def test_signal_to_the_process_group_stops_once_with_the_resume_hint(tmp_path):
    """``timeout -s INT`` signals the process and then its group: one stop, the checkpoint kept, the hint."""
    save = tmp_path / "stage1.pt"
    cmd = [sys.executable, str(ROOT / "stage1_gait.py"), "--num-envs", "2", "--num-steps", "32",
           "--total-timesteps", "6400000", "--env-workers", "1", "--update-epochs", "1", "--no-learning-curve",
           "--run-dir", str(tmp_path / "runs"), "--save", str(save)]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.time() + 300
        while not save.exists() and time.time() < deadline:
            time.sleep(0.2)
        assert save.exists(), "no iteration finished"
        os.kill(proc.pid, signal.SIGINT)
        os.killpg(proc.pid, signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stdout + stderr
    assert "again" not in stderr and "Traceback" not in stderr, stderr
    assert "continue with --resume" in stdout
    assert load(save)["global_step"] > 0


NO_TERMINATION = dict(max_joint_error_rad=1e9, fall_height_m=0.0, min_mean_speed_m_s=0.0)


def test_vector_env_without_leg_contacts_matches_single_envs():
    """The worker process builds the same model (no leg contacts here) as single envs, although its sub-envs
    share one MjData."""
    cfg = smat_env.stage_config(1, leg_self_collision=0, **NO_TERMINATION)
    vec = smat_env.SmatVecEnv(cfg, 2, seed=0, num_workers=1)
    singles = [smat_env.SmatEnv(cfg) for _ in range(2)]
    try:
        obs, _ = vec.reset(seed=0)
        for i, env in enumerate(singles):
            o, _ = env.reset(seed=i)
            assert np.array_equal(o["human"], obs["human"][i])
        rng = np.random.default_rng(1)
        for step in range(30):
            a = rng.uniform(0, 0.5, (2, smat_env.N_MUSCLES))
            obs, *_ = vec.step(a)
            for i, env in enumerate(singles):
                o, *_ = env.step(a[i])
                assert np.array_equal(o["human"], obs["human"][i]), (step, i)
    finally:
        vec.close()


def _steps_to_termination(env, a, limit=60):
    for t in range(1, limit + 1):
        if env.step(a)[2]:
            return t
    return None


def test_max_joint_error_threshold_ends_episodes():
    """--env max_joint_error_rad: a few hundredths of a radian of drift end an episode that 1e9 rad never ends
    (the height and speed terminations are off here)."""
    a = np.full(smat_env.N_MUSCLES, 0.25)
    steps = {}
    for rad in (1.0, 0.05, 1e9):
        env = smat_env.make_env(1, **dict(NO_TERMINATION, max_joint_error_rad=rad))
        env.reset(seed=0, options={"phase": 0.3})
        steps[rad] = _steps_to_termination(env, a)
    assert steps[0.05] is not None and (steps[1.0] is None or steps[0.05] < steps[1.0]), steps
    assert steps[1e9] is None
    for bad in (0.0, -0.6, float("nan")):  # every episode would end at its first step, or never
        with pytest.raises(ValueError, match="max_joint_error_rad must be positive"):
            smat_env.stage_config(1, max_joint_error_rad=bad)


def test_a_bad_joint_error_limit_is_one_error_line(tmp_path):
    """--env max_joint_error_rad 0 (the recipe's setting, mistyped) stops before any work with one line naming it."""
    out = run_script("stage1_gait", *TINY, "--env", "max_joint_error_rad", "0", "--save", tmp_path / "s1.pt",
                     cwd=tmp_path, check=False)
    assert out.returncode == 2 and "max_joint_error_rad must be positive" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr


# ---- flags whose experiments lost (docs/notebook/removed_flags.md) ----------------------------------------------
@pytest.mark.parametrize("script, flag", [
    ("stage1_gait", "--assist-start"), ("stage1_gait", "--pose-error-start"), ("stage3_exo", "--exo-bound-coef"),
    ("stage4_coadapt", "--exo-bound-coef"), ("stage4_coadapt", "--tau-max-start"),
    ("stage4_coadapt", "--exo-learning-rate"), ("stage4_coadapt", "--human-obs-applied-torque"),
])
def test_a_removed_flag_is_no_option(tmp_path, script, flag):
    """They left the stage scripts: tyro refuses them before any work."""
    value = [] if flag == "--human-obs-applied-torque" else ["1"]
    out = run_script(script, *TINY, flag, *value, cwd=tmp_path, check=False)
    assert out.returncode == 2 and flag in out.stderr, out.stderr


def test_resume_refuses_a_run_trained_with_a_removed_flag():
    """This code would continue such a run without the flag: --resume names the flag and the commit that has it.
    A checkpoint that records the flags off, or predates them, resumes."""
    from types import SimpleNamespace

    import smat.train

    args = SimpleNamespace(preset="paper", human_excitation="clip", lr_schedule="constant", num_envs=32,
                           num_steps=2048, env={}, weights={}, human_effort_coef=0.0)
    base = {"num_envs": 32, "num_steps": 2048}
    for recorded in ({"tau_max_start": None, "exo_learning_rate": None, "exo_bound_coef": 0.0}, {}):
        smat_env.check_resume_args(args, {"args": {**base, **recorded}}, "old.pt")
    ckpt = {"args": {**base, "tau_max_start": 6.0, "tau_max_ramp_steps": 458752}}
    with pytest.raises(smat_env.CheckpointError) as err:
        smat_env.check_resume_args(args, ckpt, "ramp.pt")
    message = str(err.value)
    assert "ramp.pt was trained with --tau-max-start 6.0" in message and "removed_flags.md" in message
    assert f"after commit {smat.train.REMOVED_FLAGS_LAST_COMMIT}" in message


def test_resume_checks_treat_old_checkpoints_as_the_paper_setting():
    from types import SimpleNamespace

    old = {"args": {"num_envs": 32, "num_steps": 2048}}  # a checkpoint from before presets existed
    paper = SimpleNamespace(preset="paper", human_excitation="clip", lr_schedule="constant", num_envs=32,
                            num_steps=2048, env={}, weights={}, human_effort_coef=0.0)
    smat_env.check_resume_args(paper, old, "old.pt")  # the same run: accepted
    for change in (dict(preset="fast"), dict(human_excitation="sigmoid"), dict(lr_schedule="adaptive"),
                   dict(num_steps=32), dict(human_effort_coef=0.2)):
        with pytest.raises(smat_env.CheckpointError, match="was trained with"):
            smat_env.check_resume_args(SimpleNamespace(**{**vars(paper), **change}), old, "old.pt")


def test_sigterm_right_after_sigint_counts_once():
    """torchrun's agent follows a terminal's Ctrl-C with SIGTERM to every worker."""
    stop = smat_env.StopRequest()
    try:
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.name == "SIGINT" and stop.exit_code == 130
    finally:
        stop.restore()


def test_sigmoid_mean_init_outside_0_1_is_one_error_line(tmp_path):
    out = run_script("stage1_gait", *TINY, "--human-excitation", "sigmoid", "--human-mean-init", "0",
                     cwd=tmp_path, check=False)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and "--human-mean-init must be in (0, 1)" in lines[0], out.stderr


def test_effort_coef_default_is_bitwise_off_and_its_value_lowers_the_mean_excitations(tmp_path):
    """--human-effort-coef: the paper's default 0 trains the very same weights as an explicit 0; --preset fast's
    0.2 the same as an explicit 0.2, and not the same as 0; a large value pulls every muscle's mean excitation
    down on the same observations (the penalty reaches the loss)."""
    import smat.nets

    assert smat_env.PRESETS["fast"][1]["human_effort_coef"] == 0.2
    assert "human_effort_coef" not in smat_env.PRESETS["paper"][1]
    common = [*TINY, "--lr-schedule", "constant", "--learning-rate", "1e-3", "--update-epochs", "20",
              "--run-dir", tmp_path / "runs"]
    fast = ["--preset", "fast"]
    for name, extra in (("paper", []), ("paper_zero", ["--human-effort-coef", "0"]),
                        ("fast", fast), ("fast_02", [*fast, "--human-effort-coef", "0.2"]),
                        ("zero", [*fast, "--human-effort-coef", "0"]),
                        ("effort", [*fast, "--human-effort-coef", "100"])):
        run_script("stage1_gait", *common, *extra, "--save", tmp_path / f"{name}.pt", "--run-name", name,
                   cwd=tmp_path)

    def same(a, b):
        a, b = load(tmp_path / f"{a}.pt")["human"], load(tmp_path / f"{b}.pt")["human"]
        return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)

    assert same("paper", "paper_zero") and same("fast", "fast_02") and not same("fast", "zero")
    assert load(tmp_path / "fast.pt")["args"]["human_effort_coef"] == 0.2
    env = smat_env.SmatEnv(smat_env.stage_config(1, **smat_env.PRESETS["fast"][1]["env"]))
    obs = torch.from_numpy(np.stack([env.reset(seed=s)[0]["human"] for s in range(16)]))  # what pi_h sees
    # the one iteration's update saw the observations through the normaliser's initial statistics (the
    # checkpoint's are updated with that rollout afterwards), so the same here
    first_normalizer = smat.nets.RunningMeanStd((smat_env.HUMAN_OBS_DIM,))
    excitation = {}
    for name in ("zero", "effort"):
        nets = smat.nets.load_networks(tmp_path / f"{name}.pt", expected_stage=1, parts=("human",))
        with torch.no_grad():
            mean = nets.human.mean_net(first_normalizer.normalize(obs).float())
        excitation[name] = smat_env.muscle_excitation(mean, "sigmoid").mean(0)
    assert (excitation["effort"] < excitation["zero"]).all(), excitation
    assert excitation["zero"].mean() - excitation["effort"].mean() > 0.02, excitation


def test_effort_coef_runs_in_stages_2_and_4(fast_chain, tmp_path):
    """The same penalty in the other stages that train pi_h (Stage 3 freezes it): one iteration each runs."""
    common = ["--preset", "fast", *TINY, "--run-dir", tmp_path / "runs", "--human-effort-coef", "1"]
    run_script("stage2_mass", *common, "--load", fast_chain / "stage1.pt", "--save", tmp_path / "s2.pt", cwd=tmp_path)
    run_script("stage4_coadapt", *common, "--load", fast_chain / "stage3.pt", "--save", tmp_path / "s4.pt",
               cwd=tmp_path)
    assert load(tmp_path / "s2.pt")["args"]["human_effort_coef"] == 1.0
    assert load(tmp_path / "s4.pt")["args"]["human_effort_coef"] == 1.0


@pytest.mark.parametrize("script, flag, message", [
    ("stage1_gait", "--human-effort-coef", "must be a finite number >= 0 (a negative one rewards effort)"),
])
@pytest.mark.parametrize("value", ["-1", "nan"])
def test_a_negative_or_nan_loss_coef_is_one_error_line(tmp_path, script, flag, message, value):
    proc = run_script(script, *TINY, flag, value, "--save", tmp_path / "s.pt", "--run-dir", tmp_path / "runs",
                      cwd=tmp_path, check=False)
    assert proc.returncode == 2 and proc.stderr.strip().splitlines() == [f"error: {flag} {message}, got {float(value)}"]
