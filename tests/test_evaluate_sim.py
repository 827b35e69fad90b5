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
    return dict(q=q, dq_hip=dq_hip, u=u, tau=25.0 * u, act=act, foot_bw=foot, speed=np.full(n, 1.25),
                episode=np.zeros(n), tau_max_nm=25.0, episode_lengths=[n], episode_ended=[False])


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
    assert s["peak_normalized_torque"] == pytest.approx(0.8, abs=0.02)
    assert min(abs(s["peak_torque_pct"] - 25), abs(s["peak_torque_pct"] - 75)) < 2  # |sin| peaks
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
    assert s["profiles"] is None and s["toe_off_pct_r"] is None and s["peak_normalized_torque"] is None
    assert s["negative_work_fraction"] is not None  # time-based measures remain


def _png(path):
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        return im.size


def test_sim_job_on_stage_checkpoints(chain, tmp_path):
    rc = evaluate.main(["sim", "--stage1", str(chain / "stage1.pt"), "--stage2", str(chain / "stage2.pt"),
                        "--stage4", str(chain / "stage4.pt"), "--seconds", "2", "--out-dir", str(tmp_path)])
    assert rc == 0
    numbers = json.loads((tmp_path / "sim_metrics.json").read_text())
    assert set(numbers["runs"]) == {"Stage 1", "Stage 2", "Stage 4"}
    assert set(numbers["activation_change_pct"]) == {"iliopsoas", "glutmax", "rectfem", "hamstrings", "mean"}
    for run in numbers["runs"].values():
        assert run["summary"]["seconds"] == pytest.approx(2.0)
    table = (tmp_path / "sim_table.md").read_text()
    assert "paper (%)" in table and "-10.1" in table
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
    assert evaluate.main(["sim", "--stage4", str(chain / "stage4.pt"), "--seconds", "0", "--out-dir", str(tmp_path)]) == 2
    assert "at least 1 s" in capsys.readouterr().err
