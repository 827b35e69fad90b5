"""Tests of the device-effect measurement (smat/effect.py, `evaluate.py effect`) and the zero-torque controls:
known answers for the assistance metrics, intervals that shrink with N, the torque switch in the env and in
Stage 4, and the job end to end on the tiny chain."""

import json

import mujoco
import numpy as np
import pytest

import evaluate
import smat_env
from conftest import TINY, load, run_script
from smat import effect
from smat.provenance import without_provenance
from smat.rollouts import assistance_peaks, positive_power_fraction

PCT = np.linspace(0, 100, 101)


def test_assistance_peaks_are_signed_and_timed():
    # flexion +0.83 at 75 %, extension -0.9 at 25 %: argmax |u| would pick the extension one
    u = 0.83 * np.exp(-((PCT - 75) / 8) ** 2) - 0.9 * np.exp(-((PCT - 25) / 8) ** 2)
    p = assistance_peaks(PCT, u)
    assert p["flexion_peak"] == pytest.approx(0.83, abs=1e-3) and p["flexion_peak_pct"] == 75
    assert p["extension_peak"] == pytest.approx(-0.9, abs=1e-3) and p["extension_peak_pct"] == 25
    with pytest.raises(ValueError, match="one length"):
        assistance_peaks(PCT, u[:-1])


def test_positive_power_fraction_known_answers():
    t = np.linspace(0, 2 * np.pi, 1000, endpoint=False)
    assert positive_power_fraction(np.sin(t)) == pytest.approx(0.5, abs=1e-6)
    assert positive_power_fraction(np.abs(np.sin(t))) == pytest.approx(1.0)
    # a power 0.1 negative work of 1.0 total: 0.9 positive
    p = np.r_[np.full(9, 1.0), -1.0]
    assert positive_power_fraction(p) == pytest.approx(0.9)
    assert positive_power_fraction(np.zeros(5)) is None


def test_interval_shrinks_with_n_and_is_reproducible():
    draws = np.random.default_rng(1).normal(0.2, 0.05, 2000)
    width = {}
    for n in (10, 40, 640):
        ci = effect.mean_ci(list(draws[:n]), np.random.default_rng(0))["ci"]
        width[n] = ci[1] - ci[0]
    assert width[10] > width[40] > width[640]
    assert width[40] / width[640] == pytest.approx(4.0, rel=0.35)  # ~ 1 / sqrt(N)
    a = effect.mean_ci(list(draws[:30]), np.random.default_rng(0))
    assert a == effect.mean_ci(list(draws[:30]), np.random.default_rng(0))


def test_pct_change_is_the_mean_of_per_muscle_changes():
    rng = np.random.default_rng(2)
    base = rng.uniform(0.1, 0.3, (30, 4))
    cond = base * np.array([0.8, 0.9, 1.0, 0.9])  # -20, -10, 0, -10 %: mean -10 %
    out = effect.pct_change_ci(cond, base, np.random.default_rng(0))
    assert out["mean"] == pytest.approx(-10.0) and out["n"] == [30, 30]
    assert out["ci"][0] < -10.0 < out["ci"][1]


def _walk_run(seconds=10.0, fell_at_s=None, stride_s=1.1, u_amp=0.7):
    """A synthetic episode in evaluate.simulate's format (cf. tests/test_evaluate_sim.py)."""
    from test_evaluate_sim import synthetic_run

    run = synthetic_run(cycles=int(seconds / stride_s) + 1, stride_s=stride_s, u_amp=u_amp)
    n = int(round((fell_at_s or seconds) / smat_env.CONTROL_DT_S))
    run = {k: (v[:n] if isinstance(v, np.ndarray) and len(v) >= n and k != "reference_cycle" else v)
           for k, v in run.items()}
    run["torque_scale"] = np.ones(n)
    run["fell"] = fell_at_s is not None
    return run


def test_the_device_effect_on_the_left_hip_four_and_the_hip_eight_known_answer():
    # SMAT's left iliopsoas 20 % above the control's, every other hip muscle equal: the left four +5 %, the eight
    # +2.5 %; an episode without a steady window (no "activation") counts in neither
    ctrl = {m: 0.2 for m in effect.HIP_EIGHT}
    smat = dict(ctrl, iliopsoas_l=0.24)
    per = {"SMAT": [{"activation": smat}] * 4 + [{}], "(f)": [{"activation": ctrl}] * 3}
    got = effect.other_group_effects(per, "SMAT", ["(f)"], np.random.default_rng(0))["(f)"]
    assert got["left hip four"]["mean"] == pytest.approx(5.0) and got["hip eight"]["mean"] == pytest.approx(2.5)
    assert got["left hip four"]["n"] == [4, 3] and got["left hip four"]["ci"] == pytest.approx([5.0, 5.0])


def test_episode_measures_keep_only_steady_cycles():
    full = effect.episode_measures(_walk_run())
    # cycles of 1.1 s from the first heel strike at or after 2 s: (10 - 2) / 1.1 -> 7 whole ones at most
    assert 5 <= full["n_cycles_r"] <= 7
    fell = effect.episode_measures(_walk_run(fell_at_s=6.0))
    assert fell["fell"] and fell["n_cycles_r"] < full["n_cycles_r"]
    assert fell["n_cycles_r"] <= int((6.0 - 1.0 - 2.0) / 1.1)  # none within 1 s of the fall
    cut = effect.episode_measures(_walk_run(), cut_s=5.0)  # steady from 6 s on
    assert cut["n_cycles_r"] <= int((10.0 - 6.0) / 1.1)
    assert effect.episode_measures(_walk_run(fell_at_s=2.5)).keys() == {"fell", "time_s", "n_cycles_r",
                                                                         "n_cycles_l"}
    # the synthetic command: -0.7 sin(2 pi phase) from heel strike: flexion peak +0.7 at 75 %
    peaks = assistance_peaks(PCT, full["u_profile_hs"])
    assert peaks["flexion_peak"] == pytest.approx(0.7, abs=0.02)
    assert peaks["flexion_peak_pct"] == pytest.approx(75, abs=2)
    assert full["positive_power_fraction"] == pytest.approx(1.0, abs=0.01)  # u in phase with the velocity


def _muscle_state(n, scale=1.0):
    """Constant muscle states for ``n`` steps at l~ = 1 (isometric, u = a = 0.3 x ``scale``) for the 26 muscles."""
    from smat import metabolics

    p = metabolics.muscle_parameters(smat_env.cached_model(True, 0.0, False))
    length = p.length_range_m[:, 0] + (1.0 - p.normalized_range[:, 0]) * p.optimal_fibre_length_m
    a = 0.3 * scale
    return p, {"excitation": np.full((n, 26), a), "activation": np.full((n, 26), a),
               "actuator_length_m": np.tile(length, (n, 1)), "actuator_velocity_m_s": np.zeros((n, 26)),
               "actuator_force_n": np.tile(-a * p.max_isometric_force_n, (n, 1))}


def test_episode_measures_add_the_metabolic_cost_of_the_steady_window():
    run = _walk_run()
    params, states = _muscle_state(len(run["speed"]))
    states["excitation"][:100] = 1.0  # the first 2 s, before steady state: must not count
    run.update(muscle_state=states, muscle_parameters=params, body_mass_kg=78.0)
    m = effect.episode_measures(run)
    a, b = m["steady_window"]
    assert a >= 100
    from smat import metabolics

    st = metabolics.fibre_state(params, *(states[k][a:b] for k in metabolics.STATE_KEYS))
    expect = metabolics.umberger2010(st, params)["total_w"].sum(-1).mean() / 78.0
    assert m["metabolics"]["umberger2010"]["net_rate_w_kg"] == pytest.approx(expect)
    assert m["metabolics"]["umberger2010"]["cot_j_kg_m"] == pytest.approx(expect / 1.25)  # the synthetic 1.25 m/s
    assert "metabolics" not in effect.episode_measures(_walk_run())  # no states recorded: no figure


def test_metabolic_change_and_where_it_comes_from():
    """Every muscle at 90 % of the baseline's rate: -10 % net rate, each group's change its own share."""
    def rows(scale, n=20):
        rng = np.random.default_rng(3)
        out = []
        for _ in range(n):
            rate = {m: scale * rng.uniform(0.2, 0.4) for m in smat_env.MUSCLES}
            net = sum(rate.values())
            met = {model: {"net_rate_w_kg": net, "gross_rate_w_kg": net + 1.2, "cot_j_kg_m": net / 1.25,
                           "muscle_rate_w_kg": rate, "components_w_kg": {"work_w": 0.1 * net}}
                   for model in ("umberger2010", "bhargava2004")}
            out.append({"metabolics": {**met, "positive_fibre_power_w_kg": 1.0, "negative_fibre_power_w_kg": -1.0}})
        return out

    base, cond = rows(1.0), rows(0.9)
    ch = effect.metabolic_change(cond, base, np.random.default_rng(0), muscles=True)["umberger2010"]
    assert ch["net_rate_pct"]["mean"] == pytest.approx(-10.0) and ch["cot_pct"]["mean"] == pytest.approx(-10.0)
    assert ch["net_rate_pct"]["ci"][0] < -10.0 < ch["net_rate_pct"]["ci"][1]
    groups = ch["groups"]
    assert groups["right leg"]["change_pct"]["mean"] == pytest.approx(-10.0)
    total = groups["right leg"]["delta_w_kg"]["mean"] + groups["left leg"]["delta_w_kg"]["mean"]
    net_delta = np.mean([r["metabolics"]["umberger2010"]["net_rate_w_kg"] for r in cond]) - np.mean(
        [r["metabolics"]["umberger2010"]["net_rate_w_kg"] for r in base])
    assert total == pytest.approx(net_delta)  # the legs' changes add up to the whole body's
    assert sum(v["delta_w_kg"]["mean"] for v in ch["muscles"].values()) == pytest.approx(net_delta)
    stats = effect.metabolic_stats(base, np.random.default_rng(0))
    assert stats["umberger2010"]["cot_j_kg_m"]["mean"] == pytest.approx(stats["umberger2010"]["net_rate_w_kg"]["mean"]
                                                                         / 1.25)
    assert effect.metabolic_stats([{"fell": True}], np.random.default_rng(0)) is None


def test_parse_condition_and_its_errors():
    c = effect.parse_condition("exo on S2=s2.pt,exo=s4.pt,tau=10,cut=3")
    assert (c.label, str(c.human), c.exo, c.tau_max_nm, c.cut_s) == ("exo on S2", "s2.pt", "s4.pt", 10.0, 3.0)
    assert effect.parse_condition(c.text()) == c
    for bad, msg in (("nolabel", "expected LABEL="), ("a=b.pt,foo=1", "unknown option"),
                     ("a=b.pt,tau=30", "X8-25 peak"), ("a=b.pt,scale=x", "not a number")):
        with pytest.raises(evaluate.EvaluationError, match=msg):
            effect.parse_condition(bad)


def test_zero_torque_applies_nothing_while_obs_and_rewards_see_the_command():
    exo_ids = None
    out = {}
    for scale in (1.0, 0.0):
        env = smat_env.make_env(4, exo_torque_scale=scale, min_mean_speed_m_s=0.0)
        exo_ids = [mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in smat_env.EXO_ACTUATORS]
        env.reset(seed=0)
        obs, _, _, _, info = env.step(np.r_[np.full(smat_env.N_MUSCLES, 0.2), 1.0, -0.5])
        out[scale] = (env.data.actuator_force[exo_ids] * env.model.actuator_gear[exo_ids, 0], obs, info)
    assert out[1.0][0] == pytest.approx([25.0, -12.5])
    assert np.array_equal(out[0.0][0], [0.0, 0.0])  # no torque at the hips
    torque_obs = smat_env.layout_slices(env.human_obs_layout)["exo_torque"]
    np.testing.assert_array_equal(out[0.0][1]["human"][torque_obs], [1.0, -0.5])  # the human sees the command
    u_cols = [i for i, name in enumerate(smat_env.EXO_OBS_LAYOUT) if name.startswith("u_")]
    assert 1.0 in out[0.0][1]["exo"][u_cols] and -0.5 in out[0.0][1]["exo"][u_cols]  # and so does the exo
    # the command-based reward terms are computed from u in both
    assert out[0.0][2]["reward_terms"]["r_delta_tau"] == pytest.approx(out[1.0][2]["reward_terms"]["r_delta_tau"])
    # the switch mid-episode (the fault case), and its bounds
    env = smat_env.make_env(4)
    env.reset(seed=0)
    env.set_exo_torque_scale(0.0)
    env.step(np.r_[np.full(smat_env.N_MUSCLES, 0.2), 1.0, 1.0])
    assert np.array_equal(env.data.actuator_force[exo_ids], [0.0, 0.0]) and env.applied_torque_scale == 0.0
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        env.set_exo_torque_scale(1.5)
    with pytest.raises(ValueError, match="exo_torque_scale must be in"):
        smat_env.make_env(4, exo_torque_scale=-0.1)


def test_evaluation_reads_a_checkpoint_of_a_removed_flag_unless_it_changed_pi_hs_inputs(chain, tmp_path):
    """A flag that acted in training only (the tau_max ramp) leaves a checkpoint evaluable as trained; one trained
    with --human-obs-applied-torque, whose pi_h's two torque inputs held the applied torque (the env no longer has
    that input), is refused with the commit that has it (docs/notebook/removed_flags.md)."""
    import torch

    import smat.train

    ckpt = load(chain / "stage4.pt")
    for name, recorded in (("ramp", {"tau_max_start": 6.0, "tau_max_ramp_steps": 458752}),
                           ("applied", {"tau_max_start": 6.0, "human_obs_applied_torque": True})):
        torch.save({**ckpt, "args": {**ckpt["args"], **recorded}}, tmp_path / f"{name}.pt")
    assert evaluate.CheckpointPolicy(tmp_path / "ramp.pt").env_overrides == \
        evaluate.CheckpointPolicy(chain / "stage4.pt").env_overrides
    with pytest.raises(evaluate.EvaluationError) as err:
        evaluate.CheckpointPolicy(tmp_path / "applied.pt")
    assert "--human-obs-applied-torque True" in str(err.value)
    assert f"after commit {smat.train.REMOVED_FLAGS_LAST_COMMIT}" in str(err.value)


def test_stage4_torque_zero_control_is_recorded_and_resume_must_match(chain, tmp_path):
    save = tmp_path / "b.pt"
    run_script("stage4_coadapt", *TINY, "--load", chain / "stage3.pt", "--save", save, "--exo-torque-scale", "0",
               "--run-dir", tmp_path / "runs", "--run-name", "b", "--keep-every", "1", cwd=tmp_path)
    ckpt = load(save)
    assert ckpt["args"]["exo_torque_scale"] == 0.0
    policy = evaluate.CheckpointPolicy(save)
    assert policy.env_overrides["exo_torque_scale"] == 0.0  # evaluated as trained: no torque
    # Stage 3 keeps its copies the same way (the chain's one iteration is its last: kept by default)
    assert json.loads((chain / "stage3_kept.json").read_text())["kept"][0]["path"] == "stage3_64.pt"
    kept = json.loads((tmp_path / "b_kept.json").read_text())
    assert kept["kept"][0]["path"] == "b_64.pt" and (tmp_path / "b_64.pt").is_file()
    assert 0.0 <= kept["kept"][0]["saturated_frac"] <= 1.0
    out = run_script("stage4_coadapt", *TINY, "--load", chain / "stage3.pt", "--save", save, "--resume",
                     "--total-timesteps", "128", "--run-dir", tmp_path / "runs", cwd=tmp_path, check=False)
    assert out.returncode != 0 and "trained with --exo-torque-scale 0.0" in out.stderr, out.stderr
    rows = (tmp_path / "runs" / "b" / "progress.csv").read_text().splitlines()
    assert "exo/saturated_frac" in rows[0] and "exo/cycle_flexion_peak_pct" in rows[0]


def test_keep_checkpoint_names_the_last_one_before_saturation(tmp_path):
    save = tmp_path / "s4.pt"
    for step, frac in ((100, 0.0), (200, 0.1), (300, 0.5), (400, 0.05)):
        save.write_bytes(str(step).encode())
        index = smat_env.keep_checkpoint(save, step, frac, threshold=0.2)
    assert index["last_unsaturated"] == "s4_200.pt"  # the first saturated copy (300) ends the search
    assert (tmp_path / "s4_300.pt").read_bytes() == b"300"
    index = smat_env.keep_checkpoint(save, 200, 0.1, threshold=0.2)  # a resumed run drops the later entries
    assert [k["global_step"] for k in index["kept"]] == [100, 200]


def test_exo_saturation_finds_the_cycle_peaks():
    phase = np.linspace(0, 1, 400, endpoint=False)
    sc = np.c_[np.sin(2 * np.pi * phase), np.cos(2 * np.pi * phase)]
    u_r = 0.8 * np.sin(2 * np.pi * (phase - 0.5))  # max at 75 %, min at 25 %
    u_l = 0.8 * np.sin(2 * np.pi * (phase + 0.5 - 0.5))  # the left leg half a cycle later
    out = smat_env.exo_saturation(np.c_[u_r, u_l], sc)
    assert out["exo/cycle_flexion_peak"] == pytest.approx(0.8, abs=0.02)
    assert out["exo/cycle_flexion_peak_pct"] == pytest.approx(77.5)  # the 75-80 % bin
    assert out["exo/saturated_frac"] == 0.0
    assert smat_env.exo_saturation(np.ones((10, 2)), sc[:10])["exo/saturated_frac"] == 1.0


def test_effect_job_end_to_end_is_deterministic(chain, tmp_path):
    args = ["effect", "--smat", str(chain / "stage4.pt"), "--stage2", str(chain / "stage2.pt"),
            "--control-b", str(chain / "stage4_no_rexo.pt"), "--episodes", "2", "--seconds", "4.5",
            "--hardware-limits-nm", "10", "--cut-s", "1"]
    results = []
    for k in range(2):
        assert evaluate.main(args + ["--out-dir", str(tmp_path / f"e{k}")]) == 0
        results.append(json.loads((tmp_path / f"e{k}" / "effect_metrics.json").read_text()))
    for r in results:
        r.pop("command")
    results = [without_provenance(r) for r in results]  # its date and time differ between the two runs
    assert results[0] == results[1]  # deterministic policies, named seeds, a seeded bootstrap
    r = results[0]
    assert list(r["conditions"]) == ["SMAT", "Stage 2", "(b) torque-zero", "SMAT, device off at 1 s",
                                     "SMAT exo on Stage 2 human, 10 N·m"]
    assert r["seeds"] == [0, 1] and r["conditions"]["SMAT exo on Stage 2 human, 10 N·m"]["tau_max_nm"] == 10.0
    assert r["conditions"]["Stage 2"]["exo_commands"] is False and r["conditions"]["Stage 2"]["mean_abs_u"] is None
    md = (tmp_path / "e0" / "effect_table.md").read_text()
    assert "right hip four vs Stage 2 (%)" in md and "walks / falls" in md
    # the device effect on the left hip four and all eight hip muscles too, the same statistic as the right four's
    other = r["device_effect_other_groups"]["(b) torque-zero"]
    assert set(other) == {"left hip four", "hip eight"} and "| left hip four (%) | hip eight (%) |" in md
    for group, muscles in effect.OTHER_GROUPS.items():
        smat_a = [r["conditions"]["SMAT"]["activation_hip"][m]["mean"] for m in muscles]
        ctrl_a = [r["conditions"]["(b) torque-zero"]["activation_hip"][m]["mean"] for m in muscles]
        if None in smat_a + ctrl_a:  # no steady episode in this tiny chain's condition: no figure either
            assert other[group]["mean"] is None
        else:
            assert other[group]["mean"] == pytest.approx(100 * np.mean(np.divide(smat_a, ctrl_a) - 1), rel=1e-6)
    # the metabolic figures beside them, against the baseline and the control
    assert r["metabolic_models"] == {"umberger2010": "Umberger 2010", "bhargava2004": "Bhargava 2004"}
    assert set(r["metabolic_effect"]) == {"Stage 2", "(b) torque-zero"}
    assert all("metabolics" in c and "metabolic_change_vs_baseline" in c for c in r["conditions"].values())
    assert "## Metabolic cost (steady state" in md and "Umberger 2010: net rate (W/kg)" in md
    assert (tmp_path / "e0" / "effect_fig_profile.png").stat().st_size > 10_000
    assert evaluate.main(["effect", "--smat", str(tmp_path / "missing.pt")]) == 2
