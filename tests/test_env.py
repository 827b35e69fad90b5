"""Tests of smat_env: stages, exo torque limits and mass, reward terms recomputed from the simulator state,
reference-state initialisation, the reference gait, bad input, the vector env and offscreen rendering."""

import copy
import math
import pickle

import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import smat_env as se

DT = 0.02
HUMAN_MASS_KG = 78.09
# Paper Table I, written out independently of smat_env (— = 0).
TABLE_I = {
    1: dict(r_fwd=0.8, r_muscle=0.01, r_delta_a=0.005, r_hip_act=0, r_exo=0, r_delta_tau=0, r_qpos=1, r_qvel=1,
            r_constraint=0, r_foot=0),
    2: dict(r_fwd=0.8, r_muscle=0.01, r_delta_a=0.005, r_hip_act=0, r_exo=0, r_delta_tau=0, r_qpos=1, r_qvel=1,
            r_constraint=0, r_foot=0),
    3: dict(r_fwd=1.5, r_muscle=0.15, r_delta_a=0.05, r_hip_act=2.0, r_exo=4.0, r_delta_tau=0, r_qpos=1, r_qvel=1,
            r_constraint=0.5, r_foot=0.3),
    4: dict(r_fwd=1.5, r_muscle=0.15, r_delta_a=0.05, r_hip_act=5.0, r_exo=4.0, r_delta_tau=1.0, r_qpos=1,
            r_qvel=1, r_constraint=0.5, r_foot=0.3),
}


@pytest.fixture(scope="module")
def envs():
    return {s: se.make_env(s) for s in (1, 2, 3, 4)}


def random_action(env, rng, exo_scale=1.0):
    a = rng.uniform(0.0, 0.3, se.N_MUSCLES)
    if env.n_exo:
        a = np.r_[a, rng.uniform(-exo_scale, exo_scale, 2)]
    return a


# ---- stages ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("stage", [1, 2, 3, 4])
def test_check_env_passes(envs, stage):
    check_env(envs[stage], skip_render_check=True)


@pytest.mark.parametrize("stage", [1, 4])
def test_same_seed_same_trajectory(stage):
    runs = []
    for _ in range(2):
        env = se.make_env(stage)
        rng = np.random.default_rng(3)
        obs, _ = env.reset(seed=11)
        traj = [np.r_[obs["critic"], 0.0]]
        for _ in range(40):
            obs, r, term, trunc, _ = env.step(random_action(env, rng))
            traj.append(np.r_[obs["critic"], r])
            if term or trunc:
                obs, _ = env.reset()
        runs.append(np.array(traj))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_observation_and_action_shapes(envs):
    for s, env in envs.items():
        obs, _ = env.reset(seed=0)
        assert obs["exo"].shape == (18,)
        assert obs["critic"].shape == (se.CRITIC_OBS_DIM,)  # same in all stages: the critic transfers
        assert obs["human"].shape == (147 if s == 4 else 145,)
        assert env.action_space.shape == ((26,) if s == 1 else (28,))
    # Stage 4's two extra human inputs are the exo torques currently applied.
    env = envs[4]
    env.reset(seed=0)
    a = np.r_[np.full(26, 0.1), 0.3, -0.7]
    obs, *_ = env.step(a)
    np.testing.assert_allclose(obs["human"][-2:], [0.3, -0.7], atol=1e-6)


def test_exo_observation_order_matches_history(envs):
    env = envs[3]
    env.reset(seed=1)
    d = env.data
    hist, acts = [], []
    for k in range(4):
        u = np.array([0.1 * (k + 1), -0.2 * (k + 1)])
        obs, *_ = env.step(np.r_[np.full(26, 0.1), u])
        acts.append(u)
        hist.append([d.joint("hip_flexion_r").qpos[0], d.joint("hip_flexion_l").qpos[0],
                     d.joint("hip_flexion_r").qvel[0], d.joint("hip_flexion_l").qvel[0]])
    expected = np.r_[hist[3], hist[2], hist[1], acts[3], acts[2], acts[1]]
    np.testing.assert_allclose(obs["exo"], expected, rtol=1e-6, atol=1e-6)
    assert se.EXO_OBS_LAYOUT[0] == "q_r_t" and se.EXO_OBS_LAYOUT[12] == "u_r_t-1"


# ---- exo torque and mass -----------------------------------------------------------------------------
def exo_hip_torque(env):
    """Hip-flexion generalized force of the exo actuators alone: qfrc_actuator with the current controls
    minus qfrc_actuator with the exo controls zeroed, from the same state."""
    m = env.model
    dofs = [m.jnt_dofadr[m.joint(f"hip_flexion_{s}").id] for s in "rl"]
    out = []
    for zero_exo in (False, True):
        d = mujoco.MjData(m)
        mujoco.mj_setState(m, d, _state(m, env.data), mujoco.mjtState.mjSTATE_INTEGRATION)
        if zero_exo:
            d.ctrl[26:] = 0.0
        mujoco.mj_forward(m, d)
        out.append(d.qfrc_actuator[dofs].copy())
    return out[0] - out[1]


def _state(m, d):
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    s = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, s, spec)
    return s


@pytest.mark.parametrize("stage,limit", [(2, 0.0), (3, 6.0), (4, 25.0)])
def test_exo_torque_limit(envs, stage, limit):
    env = envs[stage]
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    peak = 0.0
    for u in ([1.0, -1.0], [-1.0, 1.0], [5.0, -40.0], [0.5, 0.25]):
        env.step(np.r_[rng.uniform(0, 0.2, 26), u])
        tau = exo_hip_torque(env)
        np.testing.assert_allclose(tau, np.clip(u, -1, 1) * limit, atol=1e-9)
        peak = max(peak, np.abs(tau).max())
    assert peak == pytest.approx(limit)  # the limit is reached, never exceeded


def test_exo_adds_5_94_kg(envs):
    added = envs[2].model.body_subtreemass[0] - envs[1].model.body_subtreemass[0]
    assert envs[1].model.body_subtreemass[0] == pytest.approx(HUMAN_MASS_KG, abs=0.01)
    assert added == pytest.approx(5.94, rel=0.01)
    m = envs[2].model
    for name in ("exo_frame", "exo_thigh_r", "exo_thigh_l"):  # parented to the human segments
        parent = m.body(m.body_parentid[m.body(name).id]).name
        assert parent == {"exo_frame": "pelvis", "exo_thigh_r": "femur_r", "exo_thigh_l": "femur_l"}[name]
    exo_geoms = [g for g in range(m.ngeom) if m.geom(g).name.startswith("exo_")]
    assert exo_geoms and all(m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0 for g in exo_geoms)


# ---- rewards recomputed from the simulator state -------------------------------------------------------
def recompute_terms(env, a_prev, u, u_prev):
    """The paper's formulas (SPEC §5), evaluated independently from MuJoCo data."""
    m, d, cfg = env.model, env.data, env.config
    act = d.act[:26].copy()
    v = -d.qvel[1]  # forward = -y
    bw = HUMAN_MASS_KG * 9.81
    # imitation coordinates: pelvis height, pelvis tilt (from the pelvis body frame), hip/knee/ankle.
    # After mj_step, xmat lags qpos by one substep, so recompute the kinematics on a copy.
    pelvis = m.body("pelvis").id
    dk = copy.copy(d)
    mujoco.mj_forward(m, dk)
    x_axis = dk.xmat[pelvis].reshape(3, 3)[:, 0]  # pelvis anterior axis in world
    tilt = math.asin(x_axis[2])
    vel6 = np.zeros(6)
    mujoco.mj_objectVelocity(m, dk, mujoco.mjtObj.mjOBJ_BODY, pelvis, vel6, 0)
    right_axis = dk.xmat[pelvis].reshape(3, 3)[:, 2]
    tilt_rate = float(vel6[:3] @ right_axis)
    joints = ["hip_flexion_r", "hip_flexion_l", "knee_angle_r", "knee_angle_l", "ankle_angle_r", "ankle_angle_l"]
    q = np.r_[d.qpos[2], tilt, [d.joint(j).qpos[0] for j in joints]]
    dq = np.r_[d.qvel[2], tilt_rate, [d.joint(j).qvel[0] for j in joints]]
    q_ref, dq_ref = env.reference.q(env.phase), env.reference.dq(env.phase)
    hip_w = 0.2 if cfg.hip_imitation else 0.0
    w_pos = np.array([0.1, 1.0, hip_w, hip_w, 1.0, 1.0, 0.2, 0.2])
    w_vel = np.array([0.1, 0.1, hip_w, hip_w, 0.1, 0.1, 0.1, 0.1])
    rho = 1.25 / env.reference.speed_m_s
    hip_ids = [m.actuator(f"{n}_{s}").id for s in "rl" for n in ("iliopsoas", "glutmax", "rectfem", "hamstrings")]
    omega = np.array([d.joint("hip_flexion_r").qvel[0], d.joint("hip_flexion_l").qvel[0]])
    if cfg.exo_reward == "stage3":
        exo = DT * sum(0.5 * uj ** 2 * np.sign(uj * wj) for uj, wj in zip(u, omega))
    elif cfg.exo_reward == "stage4":
        exo = DT * sum(0.3 * uj * np.clip(wj / 2.0, -1, 1) - 0.15 * uj ** 2 - 2.0 * max(0, abs(uj) - 0.8) ** 2
                       for uj, wj in zip(u, omega))
    else:
        exo = 0.0
    sens = lambda n: d.sensor(n).data[0]  # noqa: E731
    limit_f = [sens(f"{s}_{j}_sensor") for s in "rl" for j in ("hip", "knee", "ankle", "mtp")]
    f_r, f_l = sens("r_foot") + sens("r_toes"), sens("l_foot") + sens("l_toes")
    return {
        "r_fwd": DT * math.exp(-5 * (v - 1.25) ** 2),
        "r_muscle": -DT * act.mean(),
        "r_delta_a": DT * np.mean(np.exp(-4 * (act - a_prev) ** 2)),
        "r_qpos": DT * np.sum(w_pos * np.exp(-8 * (q - q_ref) ** 2)),
        "r_qvel": DT * np.sum(w_vel * np.exp(-8 * (dq - rho * dq_ref) ** 2)),
        "r_hip_act": -DT * np.mean(d.act[hip_ids] ** 2),
        "r_exo": exo,
        "r_delta_tau": -DT * np.sum((np.asarray(u) - np.asarray(u_prev)) ** 2),
        "r_constraint": -DT * max(abs(f) for f in limit_f) / bw,
        "r_foot": -DT * max(0.0, (abs(f_r) + abs(f_l)) / bw - 1.2),
    }


@pytest.mark.parametrize("stage", [1, 2, 3, 4])
def test_reward_terms_match_paper_formulas(envs, stage):
    env = envs[stage]
    env.reset(seed=5)
    rng = np.random.default_rng(stage)
    u_prev = np.zeros(2)
    nonzero = set()
    for _ in range(25):
        a = random_action(env, rng)
        u = np.clip(a[26:], -1, 1) if env.n_exo else np.zeros(2)
        a_prev = env.data.act[:26].copy()
        _, reward, term, trunc, info = env.step(a)
        expected = recompute_terms(env, a_prev, u, u_prev)
        assert set(info["reward_terms"]) == set(expected)
        for k, v in expected.items():
            assert info["reward_terms"][k] == pytest.approx(v, rel=2e-3, abs=1e-7), k
            if abs(v) > 1e-9:
                nonzero.add(k)
        assert info["reward_weights"] == pytest.approx(TABLE_I[stage])
        assert reward == pytest.approx(sum(TABLE_I[stage][k] * info["reward_terms"][k] for k in expected), rel=1e-9)
        u_prev = u
        if term or trunc:
            env.reset()
            u_prev = np.zeros(2)
    assert {"r_fwd", "r_muscle", "r_delta_a", "r_qpos", "r_qvel", "r_hip_act"} <= nonzero
    if stage >= 3:
        assert {"r_exo", "r_delta_tau", "r_constraint"} <= nonzero


def test_weights_overridable_for_ablation():
    env = se.make_env(4, weights={"r_exo": 0.0})
    assert env.weights["r_exo"] == 0.0 and env.weights["r_delta_tau"] == 1.0
    assert se.make_env(3, tau_max_nm=3.0).model.actuator_gear[26, 0] == 3.0


# ---- reset, termination -----------------------------------------------------------------------------------
@pytest.mark.parametrize("phase", [0.0, 0.15, 0.3, 0.5, 0.62, 0.8])
def test_rsi_starts_on_the_ground_without_launch(envs, phase):
    env = envs[2]
    env.reset(seed=0, options={"phase": phase})
    d = env.data
    lowest = min(env.kin.foot_min_height(d, "r"), env.kin.foot_min_height(d, "l"))
    assert -0.005 < lowest < 0.01  # a foot on the floor, no deep penetration
    assert d.qvel[1] == pytest.approx(-1.25)  # walking forward (-y) at v*
    z0 = d.qpos[2]
    zmax, vz_max = z0, 0.0
    for _ in range(5):
        env.step(np.r_[np.full(26, 0.05), 0.0, 0.0])
        zmax, vz_max = max(zmax, d.qpos[2]), max(vz_max, d.qvel[2])
    assert zmax - z0 < 0.02 and vz_max < 0.5  # no launch


def test_zero_excitation_falls_and_terminates(envs):
    env = envs[1]
    env.reset(seed=0)
    for t in range(150):
        _, _, term, trunc, _ = env.step(np.zeros(26))
        if term:
            break
    assert term and not trunc and t < 150


def test_truncation_at_episode_length():
    env = se.make_env(1, max_episode_steps=3, fall_height_m=0.0, max_joint_error_rad=100.0)
    env.reset(seed=0)
    flags = [env.step(np.full(26, 0.2))[3] for _ in range(3)]
    assert flags == [False, False, True]


# ---- reference gait ---------------------------------------------------------------------------------------
def test_reference_toe_off_speed_and_symmetry(envs):
    env = envs[1]
    ref = env.reference
    ph = np.arange(100) / 100
    q = ref.q(ph)
    i = {c: k for k, c in enumerate(se.IMITATION_COORDS)}
    # left leg = right leg half a cycle later
    np.testing.assert_allclose(ref.q((ph + 0.5) % 1)[:, i["knee_angle_l"]], q[:, i["knee_angle_r"]], atol=1e-9)
    # model signs: knee flexion negative, peak swing flexion ~ -62 deg at ~74 %
    assert q[:, i["knee_angle_r"]].max() <= 0.01
    assert np.degrees(q[:, i["knee_angle_r"]].min()) == pytest.approx(-62.4, abs=1.5)
    # toe-off: the right foot leaves the floor (> 2 mm) after mid-stance, near 60 % of the cycle
    d = mujoco.MjData(env.model)
    clearance = []
    for k in range(100):
        env.kin.set_reference_pose(d, q[k], q[k, 0])
        mujoco.mj_kinematics(env.model, d)
        clearance.append(env.kin.foot_min_height(d, "r"))
    clearance = np.array(clearance)
    toe_off = next(k for k in range(40, 100) if clearance[k] > 0.002)
    assert 55 <= toe_off <= 66
    # speed: the imitation targets are scaled to v* = 1.25 m/s
    assert env.rho * ref.speed_m_s == pytest.approx(1.25)
    assert 1.05 <= ref.period_s <= 1.1


def _write_myoassist_npz(path, ref, n=100, drop=None, pickled=True):
    ph = np.arange(n) / n
    q = ref.q(ph)
    series = {f"q_{c}": q[:, k] for k, c in enumerate(se.IMITATION_COORDS) if c != drop}
    series.update({f"dq_{c}": ref.dq(ph)[:, k] for k, c in enumerate(se.IMITATION_COORDS)})
    series["dq_pelvis_tx"] = np.full(n, ref.speed_m_s)
    meta = {"sample_rate": n / ref.period_s}
    if pickled:
        np.savez(path, series_data=np.array(series, dtype=object), metadata=np.array(meta, dtype=object))
    else:
        np.savez(path, sample_rate=meta["sample_rate"], **series)


@pytest.mark.parametrize("pickled", [True, False])
def test_load_myoassist_npz(tmp_path, envs, pickled):
    ref = envs[1].reference
    path = tmp_path / "ref.npz"
    _write_myoassist_npz(path, ref, pickled=pickled)
    other = se.load_reference(path)
    ph = np.linspace(0, 1, 37)
    np.testing.assert_allclose(other.q(ph), ref.q(ph), atol=1e-6)
    assert other.period_s == pytest.approx(ref.period_s)
    assert other.speed_m_s == pytest.approx(ref.speed_m_s)


def test_load_opensim_csv_in_degrees_and_env_uses_it(tmp_path, envs):
    ref = envs[1].reference
    n = 60
    ph = np.arange(n) / n
    q = ref.q(ph)
    cols = ["time"] + [c for c in se.IMITATION_COORDS if c != "pelvis_ty"]
    rows = [",".join(cols)]
    for k in range(n):
        vals = [ph[k] * ref.period_s] + [np.degrees(q[k, se.IMITATION_COORDS.index(c)]) for c in cols[1:]]
        rows.append(",".join(f"{v:.8f}" for v in vals))
    path = tmp_path / "walk.csv"
    path.write_text("inDegrees=yes\n# speed_m_s: 1.26\n" + "\n".join(rows) + "\n")
    other = se.load_reference(path)
    np.testing.assert_allclose(other.q(ph)[:, 1:], q[:, 1:], atol=1e-6)
    # pelvis_ty was absent: derived by forward kinematics, which is how the default reference got its own
    np.testing.assert_allclose(other.q(ph)[:, 0], q[:, 0], atol=2e-3)
    env = se.make_env(1, reference_path=str(path))
    assert env.reference.source == str(path)


def test_reference_missing_column_is_named(tmp_path, envs):
    path = tmp_path / "bad.npz"
    _write_myoassist_npz(path, envs[1].reference, drop="knee_angle_l")
    with pytest.raises(ValueError, match="knee_angle_l"):
        se.load_reference(path)
    csv = tmp_path / "bad.csv"
    csv.write_text("hip_flexion_r,hip_flexion_l\n0,0\n")
    with pytest.raises(ValueError, match="time"):
        se.load_reference(csv)
    with pytest.raises(FileNotFoundError):
        se.load_reference(tmp_path / "nope.csv")


# ---- bad input ------------------------------------------------------------------------------------------------
def test_bad_actions_raise_named_errors(envs):
    env = envs[3]
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.r_[np.full(26, 0.1), np.nan, 0.0])
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(26))
    with pytest.raises(ValueError, match="shape"):
        envs[1].step(np.zeros(28))


def test_bad_configuration_errors():
    with pytest.raises(ValueError, match="unknown stage 5"):
        se.make_env(5)
    with pytest.raises(TypeError, match="tau_max"):
        se.make_env(3, tau_max=6.0)
    with pytest.raises(ValueError, match="25"):
        se.make_env(4, tau_max_nm=30.0)
    with pytest.raises(ValueError, match="r_exo_typo"):
        se.make_env(4, weights={"r_exo_typo": 1.0})


# ---- vector env ---------------------------------------------------------------------------------------------
def _run_vec(num_workers, steps=30):
    env = se.make_vec_env(3, 4, seed=21, num_workers=num_workers, max_episode_steps=12)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=21)
    out = [obs["critic"]]
    finals = []
    for _ in range(steps):
        a = np.c_[rng.uniform(0, 0.3, (4, 26)), rng.uniform(-1, 1, (4, 2))]
        obs, r, term, trunc, info = env.step(a)
        out.append(np.c_[obs["critic"], r, term, trunc])
        if "_final_obs" in info:
            finals.append((info["_final_obs"].copy(), info["final_obs"]["critic"].copy(), info["episode"]["l"].copy()))
    env.close()
    return np.array(out[1:]), out[0], finals


def test_vec_env_workers_match_in_process_and_single_env():
    serial, first_serial, finals_serial = _run_vec(0)
    parallel, first_parallel, finals_parallel = _run_vec(2)
    np.testing.assert_array_equal(serial, parallel)
    np.testing.assert_array_equal(first_serial, first_parallel)
    # sub-env 1 is a SmatEnv seeded with seed + 1 stepping the same actions
    env = se.make_env(3, max_episode_steps=12)
    obs, _ = env.reset(seed=22)
    np.testing.assert_array_equal(obs["critic"], first_serial[1])
    assert finals_serial, "episodes must end within 30 steps (max_episode_steps=12)"
    for (m1, f1, l1), (m2, f2, l2) in zip(finals_serial, finals_parallel):
        np.testing.assert_array_equal(m1, m2)
        np.testing.assert_array_equal(f1[m1], f2[m2])
        assert np.all(l1[m1] >= 1) and np.all(l1[m1] <= 12)


def test_vec_env_same_step_autoreset():
    env = se.make_vec_env(1, 2, seed=0, num_workers=0, max_episode_steps=3, fall_height_m=0.0,
                          max_joint_error_rad=100.0)
    obs0, _ = env.reset(seed=0)
    assert env.metadata["autoreset_mode"] == se.AutoresetMode.SAME_STEP
    a = np.full((2, 26), 0.2)
    for t in range(3):
        obs, r, term, trunc, info = env.step(a)
    assert trunc.all() and not term.any()
    # the returned observation starts the next episode; final_obs is where the old one ended
    final = info["final_obs"]["human"]
    assert info["_final_obs"].all() and np.all(info["episode"]["l"] == 3)
    assert not np.allclose(final, obs["human"])
    root_height = obs["human"][:, 24]
    ref_heights = [env._batch.envs[k].reference.lookup(env._batch.envs[k].phase)[0][0] for k in range(2)]
    np.testing.assert_allclose(root_height, ref_heights, atol=1e-5)  # a fresh RSI state
    ep_terms = info["episode"]["reward_terms"]
    total = sum(env.reward_weights[k] * ep_terms[k] for k in se.REWARD_TERMS)
    np.testing.assert_allclose(total, info["episode"]["r"], rtol=1e-9)
    env.close()


def test_vec_env_rejects_bad_actions():
    env = se.make_vec_env(1, 2, seed=0, num_workers=0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full((2, 26), np.nan))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((3, 26)))
    env.close()


# ---- rendering, pickling ------------------------------------------------------------------------------------------
def test_render_rgb_array_offscreen():
    env = se.make_env(2, render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    assert img.std() > 5  # not a blank frame
    env.close()


def test_stage_config_pickles_for_worker_processes():
    cfg = se.stage_config(4, weights={"r_exo": 0.0})
    assert pickle.loads(pickle.dumps(cfg)) == cfg


def test_vec_env_shared_mjdata_is_bitwise_separate_envs():
    """Sub-envs of one process swap their state through one MjData; that must not change a single bit."""
    n, steps = 3, 40
    rng = np.random.default_rng(1)
    actions = np.c_[rng.uniform(0, 0.3, (steps, n, 26)), rng.uniform(-1, 1, (steps, n, 2))]
    vec = se.make_vec_env(4, n, seed=5, num_workers=0, max_episode_steps=15)
    obs, _ = vec.reset(seed=5)
    got = [obs["critic"]]
    for a in actions:
        obs, r, term, trunc, _ = vec.step(a)
        got.append(np.c_[obs["critic"], r])
    vec.close()
    envs = [se.make_env(4, max_episode_steps=15) for _ in range(n)]
    first = [e.reset(seed=5 + i)[0]["critic"] for i, e in enumerate(envs)]
    want = [np.array(first)]
    for a in actions:
        rows = []
        for e, ai in zip(envs, a):
            o, r, term, trunc, _ = e.step(ai)
            if term or trunc:
                o, _ = e.reset()
            rows.append(np.r_[o["critic"].astype(np.float64), r])
        want.append(np.array(rows))
    np.testing.assert_array_equal(got[0], want[0])
    for g, w in zip(got[1:], want[1:]):
        np.testing.assert_array_equal(g, w)


def test_the_compiled_model_cache_is_the_compiled_model(tmp_path, monkeypatch):
    """build_model keeps its compile in $SMAT_MODEL_CACHE: the cached file steps bitwise like a fresh compile, a
    damaged file is compiled again and replaced, each switch has a file of its own, and 0 keeps nothing."""
    monkeypatch.setenv(se.MODEL_CACHE_VAR, str(tmp_path / "cache"))
    path = se.model_cache_path(False)
    assert path.parent == tmp_path / "cache" and path != se.model_cache_path(False, leg_self_collision=False) \
        and path != se.model_cache_path(True)
    fresh = se.build_model(False)  # compiles and writes the file
    assert path.is_file() and [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left
    cached = se.build_model(False)

    def rollout(model):
        data, rng, qpos = mujoco.MjData(model), np.random.default_rng(0), []
        for _ in range(100):
            data.ctrl[:] = rng.uniform(0.0, 1.0, model.nu)
            mujoco.mj_step(model, data)
            qpos.append(data.qpos.copy())
        return np.array(qpos)

    assert cached.names == fresh.names and np.array_equal(rollout(cached), rollout(fresh))
    path.write_bytes(b"not a model")
    assert se.build_model(False).nbody == fresh.nbody and path.stat().st_size > 1000  # compiled again, replaced
    monkeypatch.setenv(se.MODEL_CACHE_VAR, "0")
    assert se.model_cache_path(False) is None
