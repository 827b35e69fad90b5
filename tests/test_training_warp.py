"""The four stage scripts on the MuJoCo Warp backend (Warp's CPU device, a few worlds): the Stage 1 -> 4
chain hands off, freezing and widening behave as on the CPU backend, --resume works, and a checkpoint
trained on this backend (the format a GPU run writes) is evaluated in the CPU SmatEnv and exported for the
device."""

import json

import numpy as np
import pytest
import torch

import smat_env
from conftest import load, run_script

pytest.importorskip("mujoco_warp", reason="mujoco_warp is not installed (pip install -r requirements-gpu.txt)")

WARP = ["--backend", "warp", "--device", "cpu", "--no-learning-curve", "--num-envs", "2", "--num-steps", "8",
        "--total-timesteps", "16", "--minibatch-size", "16"]


@pytest.fixture(scope="module")
def warp_chain(tmp_path_factory):
    d = tmp_path_factory.mktemp("warp_chain")
    common = WARP + ["--run-dir", d / "runs"]
    run_script("stage1_gait", *common, "--save", d / "stage1.pt", cwd=d)
    run_script("stage2_mass", *common, "--load", d / "stage1.pt", "--save", d / "stage2.pt", cwd=d)
    run_script("stage3_exo", *common, "--load", d / "stage2.pt", "--save", d / "stage3.pt", cwd=d)
    run_script("stage4_coadapt", *common, "--load", d / "stage3.pt", "--save", d / "stage4.pt", cwd=d)
    return d


def test_warp_chain_hands_off(warp_chain):
    for stage in (1, 2, 3, 4):
        ckpt = load(warp_chain / f"stage{stage}.pt")
        assert set(ckpt) == set(smat_env.CHECKPOINT_KEYS + smat_env.CHECKPOINT_OPTIONAL_KEYS) and ckpt["stage"] == stage
        assert ckpt["args"]["backend"] == "warp" and ckpt["global_step"] == 16
        # a GPU run's checkpoint holds CPU tensors: loadable with weights_only on any machine
        assert all(v.device.type == "cpu" for v in ckpt["human"].values())
    s2, s3, s4 = (load(warp_chain / f"stage{k}.pt") for k in (2, 3, 4))
    for k, v in s2["human"].items():  # Stage 3 leaves pi_h bitwise unchanged
        assert torch.equal(v, s3["human"][k]), k
    assert s2["normalizer"]["human"]["count"] == s3["normalizer"]["human"]["count"]
    assert s4["human"]["mean_net.0.weight"].shape == (256, smat_env.HUMAN_OBS_DIM + 2)  # widened by two
    assert s4["normalizer"]["reward"]["count"] == pytest.approx(s3["normalizer"]["reward"]["count"] + 16)
    assert (warp_chain / "runs").is_dir() and len(list((warp_chain / "runs").glob("*/progress.csv"))) == 4


def test_hand_offs_match_the_cpu_backend(chain, tmp_path):
    """From the same CPU checkpoints, Stage 3 and Stage 4 on Warp freeze, widen and activate rewards as on CPU."""
    common = WARP + ["--run-dir", tmp_path / "runs"]
    run_script("stage3_exo", *common, "--load", chain / "stage2.pt", "--save", tmp_path / "w3.pt", cwd=tmp_path)
    run_script("stage4_coadapt", *common, "--load", chain / "stage3.pt", "--save", tmp_path / "w4.pt", cwd=tmp_path)
    cpu2, cpu3, cpu4 = (load(chain / f"stage{k}.pt") for k in (2, 3, 4))
    w3, w4 = load(tmp_path / "w3.pt"), load(tmp_path / "w4.pt")
    for k, v in cpu2["human"].items():  # frozen on both backends
        assert torch.equal(v, w3["human"][k]) and torch.equal(v, cpu3["human"][k]), k
    for ckpt in (cpu4, w4):  # widened on both, the old input columns kept, then trained a little
        assert ckpt["human"]["mean_net.0.weight"].shape == (256, smat_env.HUMAN_OBS_DIM + 2)
        assert ckpt["normalizer"]["human_exo_torque"]["mean"].shape == (2,)
    # reward activation: the same Table I weights in the env of each backend
    for stage in (3, 4):
        cpu = smat_env.make_vec_env(stage, 2, seed=0, num_workers=0)
        warp = smat_env.make_vec_env(stage, 2, seed=0, backend="warp", device="cpu")
        try:
            assert cpu.reward_weights == warp.reward_weights
        finally:
            cpu.close()
            warp.close()


def test_warp_resume_continues_from_the_saved_step(tmp_path):
    args = [*WARP[:-4], "--minibatch-size", "16", "--run-dir", tmp_path / "runs", "--save", tmp_path / "s1.pt"]
    run_script("stage1_gait", *args, "--total-timesteps", "16", cwd=tmp_path)
    out = run_script("stage1_gait", *args, "--total-timesteps", "32", "--resume", cwd=tmp_path)
    assert "global step 16 (iteration 2)" in out.stdout and "iter 2/2 | step 32 " in out.stdout
    assert load(tmp_path / "s1.pt")["global_step"] == 32


def test_warp_checkpoint_is_evaluated_and_exported_on_the_cpu(warp_chain, tmp_path):
    import deploy_exo
    import evaluate
    import smat.export

    policy = tmp_path / "exo_policy.npz"
    assert deploy_exo.main(["--export", str(warp_chain / "stage4.pt"), "--policy", str(policy)]) == 0
    np.testing.assert_allclose(smat_env.ExoPolicy.load(policy)(np.linspace(-1, 1, 18)),
                               smat.export.exo_policy_from_checkpoint(warp_chain / "stage4.pt")(np.linspace(-1, 1, 18)))
    out = tmp_path / "eval"
    assert evaluate.main(["sim", "--stage2", str(warp_chain / "stage2.pt"), "--stage4", str(warp_chain / "stage4.pt"),
                          "--seconds", "1", "--out-dir", str(out)]) == 0
    assert json.loads((out / "sim_metrics.json").read_text())
