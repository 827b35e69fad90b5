"""Tests of evaluate.py's simulation jobs: the gait-cycle measures on a synthetic rollout with known answers,
and `sim` / `ablation` end to end on the tiny checkpoints of the stage scripts."""

import json

import numpy as np
import pytest
from PIL import Image

import evaluate
import smat_env

FS = 1.0 / smat_env.CONTROL_DT_S


def synthetic_run(cycles=6, stride_s=1.1, stance=0.6, u_amp=0.8, u_phase=0.0):
    """A walking-like rollout: right stance the first 60 % of each stride, left half a stride later; hip
    angle and velocity sinusoids; exo command u = u_amp sin(2 pi (phase - u_phase)) in phase with velocity."""
    n = int(round(cycles * stride_s * FS)) + 1
    t = np.arange(n) / FS
    phase = (t / stride_s + 0.75) % 1.0  # start in the right swing: its first contact is a heel strike
    phase_l = (phase + 0.5) % 1.0
    foot = np.c_[(phase < stance) * 0.9, (phase_l < stance) * 0.9]
    q_hip = np.c_[0.4 * np.cos(2 * np.pi * phase), 0.4 * np.cos(2 * np.pi * phase_l)]
    dq_hip = np.c_[-0.4 * 2 * np.pi / stride_s * np.sin(2 * np.pi * phase),
                   -0.4 * 2 * np.pi / stride_s * np.sin(2 * np.pi * phase_l)]
    u = np.c_[-u_amp * np.sin(2 * np.pi * (phase - u_phase)), -u_amp * np.sin(2 * np.pi * (phase_l - u_phase))]
    q = np.zeros((n, 6))
    q[:, 0], q[:, 3] = q_hip[:, 0], q_hip[:, 1]
    q[:, 1], q[:, 4] = -0.5 * (1 - np.cos(2 * np.pi * phase)), -0.5 * (1 - np.cos(2 * np.pi * phase_l))
    q[:, 2], q[:, 5] = 0.2 * np.sin(4 * np.pi * phase), 0.2 * np.sin(4 * np.pi * phase_l)
    act = np.full((n, smat_env.N_MUSCLES), 0.1)
    pct = np.linspace(0, 1, evaluate.N_CYCLE_POINTS)
    ref_cycle = {j: 0.3 * np.cos(2 * np.pi * pct + k) for k, j in enumerate(evaluate.SIM_JOINTS)}
    return dict(q=q, q_ref=0.9 * q, dq_hip=dq_hip, u=u, tau=25.0 * u, act=act, foot_bw=foot, speed=np.full(n, 1.25),
                episode=np.zeros(n), tau_max_nm=25.0, episode_lengths=[n], episode_ended=[False],
                reference_cycle=ref_cycle)


def falling_run(episode_steps=(12, 20, 9, 30)):
    """A rollout that falls: episodes of these lengths (steps), each a reset after a fall."""
    run = synthetic_run(cycles=2)
    n = sum(episode_steps)
    for k, v in run.items():
        if isinstance(v, np.ndarray) and v.shape[:1] == (len(run["episode"]),):
            run[k] = v[:n].copy()
    run["episode"] = np.repeat(np.arange(len(episode_steps)), episode_steps).astype(float)
    run["episode_lengths"], run["episode_ended"] = list(episode_steps), [True] * (len(episode_steps) - 1) + [False]
    return run


def test_heel_strike_cycles_and_toe_off():
    run = synthetic_run()
    cyc = evaluate.heel_strike_cycles(run["foot_bw"][:, 0], run["episode"])
    assert len(cyc) >= 4
    for a, b, toe in cyc:
        assert (b - a) / FS == pytest.approx(1.1, abs=0.03)
        assert 100 * (toe - a) / (b - a) == pytest.approx(60.0, abs=2.5)
    # a new episode breaks the cycle sequence
    run["episode"][len(run["episode"]) // 2:] = 1
    assert len(evaluate.heel_strike_cycles(run["foot_bw"][:, 0], run["episode"])) < len(cyc)


def test_sim_summary_known_answers():
    s = evaluate.sim_summary(synthetic_run(), min_cycles=3)
    assert s["toe_off_pct_r"]["mean"] == pytest.approx(60.0, abs=2.5)
    assert s["toe_off_pct_l"]["mean"] == pytest.approx(60.0, abs=2.5)
    assert all(r > 0.99 for r in s["symmetry_r"].values())  # left = right shifted by half a cycle
    # u = -0.8 sin(2 pi phase) from heel strike: the signed flexion peak +0.8 at 75 %, extension -0.8 at 25 %
    assert s["flexion_peak"] == pytest.approx(0.8, abs=0.02) and s["flexion_peak_pct"] == pytest.approx(75, abs=2)
    assert s["extension_peak"] == pytest.approx(-0.8, abs=0.02) and s["extension_peak_pct"] == pytest.approx(25, abs=2)
    # u in phase with the velocity: no negative work, nothing opposing
    assert s["negative_work_fraction"] == pytest.approx(0.0, abs=0.02)
    assert s["opposing_fraction"] == pytest.approx(0.0, abs=0.02)
    # u against the velocity: all negative
    opp = evaluate.sim_summary(synthetic_run(u_phase=0.5), min_cycles=3)
    assert opp["opposing_fraction"] == pytest.approx(1.0, abs=0.02)
    # a quarter-cycle shift: half the samples with negative power
    quarter = evaluate.sim_summary(synthetic_run(u_phase=0.25), min_cycles=3)
    assert quarter["negative_work_fraction"] == pytest.approx(0.5, abs=0.05)


def test_too_few_cycles_gives_na_not_an_error():
    run = synthetic_run(cycles=2)
    s = evaluate.sim_summary(run, min_cycles=3)
    assert s["profiles"] is None and s["toe_off_pct_r"] is None and s["flexion_peak"] is None
    assert s["negative_work_fraction"] is not None  # time-based measures remain


def _figure_runs(run, labels=("Stage 1", "Stage 2", "Stage 4")):
    return {k: {"summary": evaluate.sim_summary(run, 3), "run": run} for k in labels}


def test_sim_figures_cycle_based_draw_both_legs_and_the_reference():
    figs = evaluate.sim_figures(_figure_runs(synthetic_run(cycles=8)))
    ax2 = figs["fig2_kinematics"].get_axes()
    assert "right solid, left dashed" in figs["fig2_kinematics"]._suptitle.get_text()
    for ax in ax2:
        labels = [ln.get_label() for ln in ax.get_lines()]
        assert any("(l," in lb for lb in labels) and any("(r," in lb for lb in labels)
        dashed = [ln for ln in ax.get_lines() if "(l," in ln.get_label()]
        assert all(ln.get_linestyle() == "--" for ln in dashed)
        ref = [ln for ln in ax.get_lines() if ln.get_label() == "reference gait"]
        assert len(ref) == 1 and ref[0].get_xydata().shape == (evaluate.N_CYCLE_POINTS, 2)
        assert ax.get_title().split(")")[0] != ax.get_ylabel()  # no label said twice
    k = evaluate.SIM_JOINTS.index("hip_flexion")
    ref_hip = [ln for ln in ax2[0].get_lines() if ln.get_label() == "reference gait"][0]
    assert np.allclose(ref_hip.get_ydata(), np.degrees(0.3 * np.cos(2 * np.pi * np.linspace(0, 1, 101) + k)))
    assert [ax.get_title()[:3] for ax in ax2] == ["(a)", "(b)", "(c)"]
    assert [ax.get_title()[:3] for ax in figs["fig3_stage4_profiles"].get_axes()] == ["(a)", "(b)", "(c)"]
    assert [ax.get_title()[:3] for ax in figs["fig4_hip_muscles"].get_axes()] == ["(a)", "(b)", "(c)", "(d)"]
    ylabels = [ax.get_ylabel() for ax in ax2]
    assert len(set(ylabels)) == 3


def test_sim_figures_time_series_break_at_resets_and_mark_them():
    run = falling_run((12, 20, 9, 30))
    figs = evaluate.sim_figures(_figure_runs(run, ("Stage 1", "Stage 4")))
    starts_s = np.array([12, 32, 41]) * smat_env.CONTROL_DT_S
    for name in ("fig2_kinematics", "fig3_stage4_profiles"):
        fig = figs[name]
        assert "resets after falls" in fig._suptitle.get_text()
        for ax in fig.get_axes():
            lines = ax.get_lines()
            legs = [ln for ln in lines if ln.get_label().endswith(("(r)", "(l)")) and "reference" not in ln.get_label()]
            assert {ln.get_label()[-3:] for ln in legs} == {"(r)", "(l)"}  # both legs drawn
            for ln in legs:
                y = np.asarray(ln.get_ydata(), dtype=float)
                assert np.isnan(y).sum() == 3  # broken once per reset, no line across it
            verticals = [ln for ln in lines if np.ndim(ln.get_xdata()) and len(ln.get_xdata()) == 2
                         and ln.get_xdata()[0] == ln.get_xdata()[1]]
            assert np.allclose(sorted({float(v.get_xdata()[0]) for v in verticals}), starts_s)
            assert any("reset after a fall" in ln.get_label() for ln in verticals)
    hip_ax = figs["fig2_kinematics"].get_axes()[0]
    assert any("reference" in ln.get_label() for ln in hip_ax.get_lines())


def test_falling_rollouts_leave_out_speed_and_activation_change():
    s = evaluate.sim_summary(falling_run(), min_cycles=3)
    assert s["walking"] is False and s["mean_speed_m_s"] is None
    assert s["mean_speed_all_samples_m_s"] == pytest.approx(1.25)
    walk = evaluate.sim_summary(synthetic_run(), min_cycles=3)
    assert walk["walking"] is True and walk["mean_speed_m_s"] == pytest.approx(1.25)


def _png(path):
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        return im.size


def test_sim_job_on_stage_checkpoints(chain, tmp_path, capsys):
    rc = evaluate.main(["sim", "--stage1", str(chain / "stage1.pt"), "--stage2", str(chain / "stage2.pt"),
                        "--stage4", str(chain / "stage4.pt"), "--seconds", "2", "--out-dir", str(tmp_path)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "sim: [1/3] Stage 1" in printed and "sim: [3/3] Stage 4" in printed  # progress before each rollout
    numbers = json.loads((tmp_path / "sim_metrics.json").read_text())
    assert set(numbers["runs"]) == {"Stage 1", "Stage 2", "Stage 4"}
    for run in numbers["runs"].values():
        assert run["summary"]["seconds"] == pytest.approx(2.0)
    table = (tmp_path / "sim_table.md").read_text()
    # the tiny checkpoints fall within a second: no activation change beside the paper's, no mean speed
    assert not any(r["summary"]["walking"] for r in numbers["runs"].values())
    assert "activation_change_pct" not in numbers and "Not computed" in table and "−10.1 %" in table
    assert "| 0/0 |" in table and "Mean speed —" in table
    for name in ("fig2_kinematics", "fig3_stage4_profiles", "fig4_hip_muscles"):
        assert _png(tmp_path / f"sim_{name}.png")[0] > 500


def test_ablation_job(chain, tmp_path):
    args = ["ablation", "--seconds", "1", "--out-dir", str(tmp_path),
            "--checkpoint", f"SMAT={chain / 'stage4.pt'}", f"Stage 3 only={chain / 'stage3.pt'}",
            f"Stage 4 only={chain / 'stage4_no_stage3.pt'}", f"Stage 4 only={chain / 'stage4_no_stage3.pt'}",
            f"w/o r_exo={chain / 'stage4_no_rexo.pt'}"]
    assert evaluate.main(args) == 0
    numbers = json.loads((tmp_path / "ablation_metrics.json").read_text())
    assert list(numbers["conditions"]) == ["SMAT", "Stage 3 only", "Stage 4 only", "w/o r_exo"]
    assert len(numbers["conditions"]["Stage 4 only"]["runs"]) == 2
    assert numbers["conditions"]["Stage 3 only"]["runs"][0]["tau_max_nm"] == 6.0
    assert _png(tmp_path / "ablation_fig5.png")[0] > 500


def test_sim_bad_input(chain, tmp_path, capsys):
    assert evaluate.main(["sim", "--stage2", str(chain / "stage3.pt"), "--out-dir", str(tmp_path)]) == 2
    assert "Stage 3 checkpoint was given as --stage2" in capsys.readouterr().err
    assert evaluate.main(["sim", "--out-dir", str(tmp_path)]) == 2
    assert evaluate.main(["sim", "--stage4", str(tmp_path / "missing.pt"), "--out-dir", str(tmp_path)]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    assert evaluate.main(["ablation", "--checkpoint", f"S2={chain / 'stage2.pt'}", "--out-dir", str(tmp_path)]) == 2
    assert "no exo policy" in capsys.readouterr().err
    assert evaluate.main(["ablation", "--checkpoint", "no-equals-sign", "--out-dir", str(tmp_path)]) == 2
    assert evaluate.main(["sim", "--stage4", str(chain / "stage4.pt"), "--seconds", "0",
                          "--out-dir", str(tmp_path)]) == 2
    assert "at least 1 s" in capsys.readouterr().err
