"""smat.nets: the canonical networks are the stage scripts' own (source compared, scripts not run), and the one
reader of a checkpoint's networks builds what the scripts saved, with clear errors for what does not fit."""

import ast
import difflib
import inspect
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import smat_env
import smat.nets
from smat.export import exo_policy_from_checkpoint

ROOT = Path(__file__).resolve().parent.parent
# Which copies each stage script holds: Stages 1-2 train pi_h and V_psi, Stages 3-4 also pi_e. (tests/test_copies.py
# finds and compares every other definition the stage scripts, or a script and a module, share by copy.)
EXPECTED = {
    "stage1_gait.py": {"layer_init", "HumanActor", "Critic", "RunningMeanStd"},
    "stage2_mass.py": {"layer_init", "HumanActor", "Critic", "RunningMeanStd"},
    "stage3_exo.py": {"layer_init", "HumanActor", "ExoActor", "Critic", "RunningMeanStd"},
    "stage4_coadapt.py": {"layer_init", "HumanActor", "ExoActor", "Critic", "RunningMeanStd"},
}


def script_copies(script: str) -> dict[str, str]:
    source = (ROOT / script).read_text()
    return {node.name: ast.get_source_segment(source, node) for node in ast.parse(source).body
            if isinstance(node, (ast.ClassDef, ast.FunctionDef)) and node.name in smat.nets.NETWORK_CLASSES}


@pytest.mark.parametrize("script", sorted(EXPECTED))
def test_stage_scripts_copies_are_identical_to_smat_nets(script):
    copies = script_copies(script)
    assert set(copies) == EXPECTED[script]
    for name, text in copies.items():
        canonical = inspect.getsource(getattr(smat.nets, name)).rstrip("\n")
        diff = "\n".join(difflib.unified_diff(canonical.splitlines(), text.splitlines(), "smat/nets.py", script,
                                              lineterm=""))
        assert text == canonical, f"{script}: {name} differs from smat.nets.{name}:\n{diff}"


def _randomised(module, seed):
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.3)
    return module


def _rms(dim, seed):
    rms = smat.nets.RunningMeanStd((dim,))
    rng = np.random.default_rng(seed)
    rms.update(torch.from_numpy(rng.normal(rng.normal(0, 1, dim), rng.uniform(0.2, 2, dim), (64, dim))))
    return rms


def _checkpoint(stage=4, widened=True):
    body = smat_env.HUMAN_OBS_DIM
    human = _randomised(smat.nets.HumanActor(body + (2 if widened else 0)), 1)
    exo = _randomised(smat.nets.ExoActor(), 2)
    critic = _randomised(smat.nets.Critic(), 3)
    norm = {"human": _rms(body, 4).state_dict(), "human_exo_torque": _rms(2, 5).state_dict() if widened else None,
            "exo": _rms(smat_env.EXO_OBS_DIM, 6).state_dict(), "critic": _rms(smat_env.CRITIC_OBS_DIM, 7).state_dict(),
            "reward": _rms(1, 8).state_dict()}
    ckpt = {"version": smat_env.CHECKPOINT_VERSION, "stage": stage, "human": human.state_dict(),
            "exo": exo.state_dict() if stage >= 3 else None, "critic": critic.state_dict(), "normalizer": norm,
            "args": {"seed": 1}, "global_step": 0, "optimizer": {}}
    return ckpt, human, exo, critic


def test_networks_from_a_checkpoint_compute_what_was_saved():
    ckpt, human, exo, critic = _checkpoint()
    nets = smat.nets.networks_from_checkpoint(ckpt, "stage4.pt")
    assert nets.stage == 4 and nets.args == {"seed": 1}
    x = torch.randn(5, smat_env.HUMAN_OBS_DIM + 2)
    e, c = torch.randn(5, smat_env.EXO_OBS_DIM), torch.randn(5, smat_env.CRITIC_OBS_DIM)
    with torch.no_grad():
        assert torch.equal(nets.human.mean_net(x), human.mean_net(x))
        assert torch.equal(nets.exo.mean_net(e), exo.mean_net(e))
        assert torch.equal(nets.critic(c), critic(c))
    for rms, key in ((nets.human_rms, "human"), (nets.human_exo_torque_rms, "human_exo_torque"),
                     (nets.exo_rms, "exo"), (nets.critic_rms, "critic")):
        assert torch.equal(rms.mean, ckpt["normalizer"][key]["mean"]) and rms.count == ckpt["normalizer"][key]["count"]
    only_exo = smat.nets.networks_from_checkpoint(ckpt, "stage4.pt", parts=("exo",))
    assert only_exo.human is None and only_exo.critic is None and only_exo.exo is not None


def test_a_stage_2_checkpoint_has_no_exo_actor_and_no_widened_inputs():
    ckpt, *_ = _checkpoint(stage=2, widened=False)
    nets = smat.nets.networks_from_checkpoint(ckpt, "stage2.pt")
    assert nets.exo is None and nets.exo_rms is None and nets.human_exo_torque_rms is None
    assert nets.human.mean_net[0].in_features == smat_env.HUMAN_OBS_DIM


@pytest.mark.parametrize("break_it, message", [
    (lambda c: c["exo"].pop("mean_net.2.weight"), "exo actor weights do not fit"),
    (lambda c: c["normalizer"].pop("exo"), "no 'exo' observation normaliser"),
    (lambda c: c["normalizer"]["exo"].pop("count"), "'exo' observation normaliser is incomplete"),
    (lambda c: c["normalizer"].update(human_exo_torque=None), r"takes \d+ inputs but its normalisers cover \d+"),
    (lambda c: c["human"].pop("mean_net.0.weight"), "human network is incomplete"),
    (lambda c: c["normalizer"]["critic"].update(mean=torch.zeros(3, dtype=torch.float64)), r"shape \(3,\)"),
])
def test_what_does_not_fit_is_named(break_it, message):
    ckpt, *_ = _checkpoint()
    break_it(ckpt)
    with pytest.raises(smat.nets.CheckpointError, match=message):
        smat.nets.networks_from_checkpoint(ckpt, "stage4.pt")


def test_exported_numpy_policy_matches_the_training_forward_pass(tmp_path):
    ckpt, *_ = _checkpoint()
    path = tmp_path / "stage4.pt"
    smat_env.save_checkpoint(path, ckpt)
    policy = exo_policy_from_checkpoint(path)
    nets = smat.nets.load_networks(path, expected_stage=4, parts=("exo",))
    obs = np.random.default_rng(9).normal(0, 2, (64, smat_env.EXO_OBS_DIM))
    with torch.no_grad():
        u = nets.exo.mean_net(nets.exo_rms.normalize(torch.from_numpy(obs))).clamp(-1, 1).double().numpy()
    assert np.max(np.abs(policy(obs) - u)) < 1e-5 and np.ptp(u) > 0.1
    assert policy.stage == 4 and policy.source == "stage4.pt"
    assert math.isclose(policy.obs_clip, nets.exo_rms.clip) and math.isclose(policy.obs_eps, nets.exo_rms.epsilon)


def test_the_mirror_swaps_right_and_left_at_every_lag():
    layout, mirror = smat_env.EXO_OBS_LAYOUT, smat_env.EXO_OBS_MIRROR
    def swap(name):
        return name.replace("_r", "_#").replace("_l", "_r").replace("_#", "_l")
    assert [layout[j] for j in mirror] == [swap(name) for name in layout]
    assert layout[mirror[0]] == "q_l_t" and layout[mirror[-1]] == "u_r_t-3"
    assert all(mirror[mirror[i]] == i != mirror[i] for i in range(len(mirror)))  # an involution that moves all


def test_a_symmetric_exo_actor_commands_the_left_leg_as_the_right_one_mirrored():
    exo = _randomised(smat.nets.ExoActor(symmetric=True), 2)
    assert exo.mean_net[-1].out_features == 1 and exo.log_std.shape == (2,)
    obs = torch.randn(7, smat_env.EXO_OBS_DIM)
    mirrored = obs[:, list(smat_env.EXO_OBS_MIRROR)]
    with torch.no_grad():
        u, u_m = exo.mean(obs), exo.mean(mirrored)
        assert u.shape == (7, 2) and torch.equal(u[:, 0], exo.mean_net(obs)[:, 0])
        assert torch.equal(u[:, [1, 0]], u_m)  # a mirrored gait gets the mirrored command
        assert torch.equal(exo.dist(obs).mean, u)
    plain = _randomised(smat.nets.ExoActor(), 2)  # the default: two outputs, no mirror
    with torch.no_grad():
        assert torch.equal(plain.mean(obs), plain.mean_net(obs))


def test_a_symmetric_checkpoint_loads_exports_and_runs_in_numpy(tmp_path):
    ckpt, *_ = _checkpoint()
    ckpt["exo"] = _randomised(smat.nets.ExoActor(symmetric=True), 2).state_dict()
    path = tmp_path / "stage4.pt"
    smat_env.save_checkpoint(path, ckpt)
    nets = smat.nets.load_networks(path, expected_stage=4, parts=("exo",))
    assert nets.exo.symmetric
    policy = exo_policy_from_checkpoint(path)
    assert policy.symmetric
    policy.save(tmp_path / "p.npz")
    reloaded = smat_env.ExoPolicy.load(tmp_path / "p.npz")
    assert reloaded.symmetric
    obs = np.random.default_rng(9).normal(0, 2, (64, smat_env.EXO_OBS_DIM))
    with torch.no_grad():
        u = nets.exo.mean(nets.exo_rms.normalize(torch.from_numpy(obs))).clamp(-1, 1).double().numpy()
    assert np.max(np.abs(reloaded(obs) - u)) < 1e-5 and np.ptp(u[:, 1]) > 0.1
    with pytest.raises(ValueError, match=r"\(\(2, 64\), \(2,\)\)"):  # a one-output network read as a plain one
        smat_env.ExoPolicy(reloaded.weights, reloaded.obs_mean, reloaded.obs_var)
