"""The SMAT networks and the one reader of a stage checkpoint's networks (torch; for evaluation and export).

The four stage scripts stay self-contained (cleanRL style, importing only ``smat_env``), so each keeps an
inline copy of its networks. The canonical copies live here and everything else that reads a checkpoint's
networks uses them: ``evaluate.py`` (the deterministic policy of a checkpoint) and ``smat/export.py`` (the
exo actor as the device's NumPy policy). ``tests/test_nets.py`` and ``tests/test_copies.py`` check that every
stage script's copies of ``layer_init``, ``HumanActor``, ``ExoActor``, ``Critic`` and ``RunningMeanStd`` are
identical to these. Reading a checkpoint needs torch only: this module imports ``smat.train``, ``smat.spec``
and ``exo_device.contract``, not ``smat_env`` (no MuJoCo, no gymnasium).

    nets = load_networks("stage4.pt")            # CheckpointNetworks: stage, args, the actors, critic, normalisers
    u = nets.exo.mean(nets.exo_rms.normalize(obs_exo))
"""

from __future__ import annotations

import os
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
from torch.distributions.normal import Normal

from exo_device.contract import EXO_OBS_DIM, EXO_OBS_MIRROR
from smat.spec import CRITIC_OBS_DIM, N_MUSCLES
from smat.train import CheckpointError, exo_is_symmetric, load_checkpoint, load_weights

# The classes below are the stage scripts' own, word for word (tests/test_nets.py compares their source), and
# there they read these names from smat_env. Here they come from the modules without a simulator, so
# that reading a checkpoint's networks needs torch but neither MuJoCo nor gymnasium.
smat_env = types.SimpleNamespace(N_MUSCLES=N_MUSCLES, EXO_OBS_DIM=EXO_OBS_DIM, EXO_OBS_MIRROR=EXO_OBS_MIRROR,
                                 CRITIC_OBS_DIM=CRITIC_OBS_DIM,
                                 CheckpointError=CheckpointError)

NETWORK_CLASSES = ("layer_init", "HumanActor", "ExoActor", "Critic", "RunningMeanStd")  # the stage scripts' copies


# ------------------------------------------------------------------------------------------------------
# The networks, exactly as in the stage scripts (stage1/2: HumanActor and Critic; stage3/4: also ExoActor)
# ------------------------------------------------------------------------------------------------------
def layer_init(layer: nn.Linear, std: float = np.sqrt(2), bias_const: float = 0.0) -> nn.Linear:
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class HumanActor(nn.Module):
    """pi_h: MLP [256, 128] (tanh) -> mean of a Gaussian over the 26 muscle excitations."""

    def __init__(self, obs_dim: int, log_std_init: float = -1.0):
        super().__init__()
        self.mean_net = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 256)), nn.Tanh(),
            layer_init(nn.Linear(256, 128)), nn.Tanh(),
            layer_init(nn.Linear(128, smat_env.N_MUSCLES), std=0.01),
        )
        self.log_std = nn.Parameter(torch.full((smat_env.N_MUSCLES,), float(log_std_init)))

    def dist(self, obs: torch.Tensor) -> Normal:
        mean = self.mean_net(obs)
        return Normal(mean, self.log_std.exp().expand_as(mean))


class ExoActor(nn.Module):
    """pi_e: MLP [128, 64] (tanh) on the 18-number exo observation -> mean of a Gaussian over [u_r, u_l].

    ``symmetric`` (the authors' ``exo_symmetric_forward``; not in the paper): one MLP with one output, the right
    leg's command, run again on the left/right mirror of the (normalised) observation for the left leg's. Each
    leg keeps its own log-std."""

    def __init__(self, log_std_init: float = -0.5, symmetric: bool = False):
        super().__init__()
        self.symmetric = symmetric
        self.mean_net = nn.Sequential(
            layer_init(nn.Linear(smat_env.EXO_OBS_DIM, 128)), nn.Tanh(),
            layer_init(nn.Linear(128, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, 1 if symmetric else 2), std=0.01),
        )
        self.log_std = nn.Parameter(torch.full((2,), float(log_std_init)))

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        if not self.symmetric:
            return self.mean_net(obs)
        return torch.cat([self.mean_net(obs), self.mean_net(obs[..., list(smat_env.EXO_OBS_MIRROR)])], dim=-1)

    def dist(self, obs: torch.Tensor) -> Normal:
        mean = self.mean(obs)
        return Normal(mean, self.log_std.exp().expand_as(mean))


class Critic(nn.Module):
    """V_psi: MLP [256, 128] (tanh) on the full system state; the same input in every stage."""

    def __init__(self, obs_dim: int = smat_env.CRITIC_OBS_DIM):
        super().__init__()
        self.net = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 256)), nn.Tanh(),
            layer_init(nn.Linear(256, 128)), nn.Tanh(),
            layer_init(nn.Linear(128, 1), std=1.0),
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


class RunningMeanStd:
    """Running mean and variance (Chan et al. parallel merge), float64.

    ``update`` merges a batch; under torch.distributed the batch moments are summed over processes first,
    so every process holds the same statistics. ``normalize`` = clip((x - mean) / sqrt(var + eps), +-clip).
    """

    def __init__(self, shape: tuple[int, ...], clip: float = 10.0, epsilon: float = 1e-8, device="cpu"):
        self.mean = torch.zeros(shape, dtype=torch.float64, device=device)
        self.var = torch.ones(shape, dtype=torch.float64, device=device)
        self.count = 1e-4
        self.clip, self.epsilon = clip, epsilon

    def update(self, x: torch.Tensor) -> None:
        x = x.reshape(-1, *self.mean.shape).double()
        n_batch = torch.full((1,), float(x.shape[0]), dtype=torch.float64, device=x.device)
        moments = torch.cat([n_batch, x.sum(0).flatten(), (x * x).sum(0).flatten()])
        if dist.is_initialized():
            dist.all_reduce(moments)
        n = moments[0].item()
        k = self.mean.numel()
        batch_mean = (moments[1:1 + k] / n).reshape(self.mean.shape)
        batch_var = (moments[1 + k:] / n).reshape(self.mean.shape) - batch_mean ** 2
        delta = batch_mean - self.mean
        total = self.count + n
        self.mean = self.mean + delta * n / total
        m2 = self.var * self.count + batch_var.clamp(min=0) * n + delta ** 2 * self.count * n / total
        self.var = m2 / total
        self.count = total

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.mean) / torch.sqrt(self.var + self.epsilon)).clamp(-self.clip, self.clip).float()

    def state_dict(self) -> dict:
        return {"mean": self.mean.clone(), "var": self.var.clone(), "count": float(self.count),
                "clip": float(self.clip), "epsilon": float(self.epsilon)}

    def load_state_dict(self, sd: dict) -> None:
        if tuple(sd["mean"].shape) != tuple(self.mean.shape):
            raise smat_env.CheckpointError(f"normaliser statistics have shape {tuple(sd['mean'].shape)}, expected "
                             f"{tuple(self.mean.shape)}")
        self.mean = sd["mean"].to(self.mean.device, torch.float64).clone()
        self.var = sd["var"].to(self.var.device, torch.float64).clone()
        self.count, self.clip, self.epsilon = float(sd["count"]), float(sd["clip"]), float(sd["epsilon"])


# ------------------------------------------------------------------------------------------------------
# Reading a checkpoint's networks
# ------------------------------------------------------------------------------------------------------
PARTS = ("human", "exo", "critic")


@dataclass
class CheckpointNetworks:
    """The networks of one stage checkpoint with their observation normalisers; None where it has none
    (no exo actor before Stage 3, no exo-torque inputs outside a widened Stage 4) or where not asked for."""

    path: Path
    stage: int
    args: dict
    human: Optional[HumanActor] = None
    human_rms: Optional[RunningMeanStd] = None  # the body part of pi_h's input
    human_exo_torque_rms: Optional[RunningMeanStd] = None  # Stage 4's two widened inputs [u_r, u_l]
    exo: Optional[ExoActor] = None
    exo_rms: Optional[RunningMeanStd] = None
    critic: Optional[Critic] = None
    critic_rms: Optional[RunningMeanStd] = None


def _weights(ckpt: dict, part: str, key: str, path: Path) -> torch.Tensor:
    try:
        return ckpt[part][key]
    except (KeyError, TypeError):
        raise CheckpointError(f"{path}: the {part} network is incomplete (no {key!r})") from None


def _normaliser(ckpt: dict, name: str, shape: tuple[int, ...], path: Path) -> RunningMeanStd:
    norm = ckpt["normalizer"]
    sd = norm.get(name) if isinstance(norm, dict) else None
    if not isinstance(sd, dict):
        raise CheckpointError(f"{path}: the checkpoint has no {name!r} observation normaliser")
    missing = [k for k in ("mean", "var", "count", "clip", "epsilon") if k not in sd]
    if missing:
        raise CheckpointError(f"{path}: the {name!r} observation normaliser is incomplete (no {missing})")
    rms = RunningMeanStd(shape)
    rms.load_state_dict(sd)
    return rms


def networks_from_checkpoint(ckpt: dict, path: str | os.PathLike, parts: Sequence[str] = PARTS) -> CheckpointNetworks:
    """Build the networks named in ``parts`` (of ``PARTS``) from a checkpoint dict (``smat.train.load_checkpoint``),
    with their normalisers, in eval mode. Raises CheckpointError naming what is missing or does not fit."""
    p = Path(path)
    unknown = [x for x in parts if x not in PARTS]
    if unknown:
        raise ValueError(f"unknown network parts {unknown}; choose from {PARTS}")
    nets = CheckpointNetworks(path=p, stage=int(ckpt["stage"]), args=dict(ckpt.get("args") or {}))
    if "human" in parts and ckpt["human"] is not None:
        human_dim = int(_weights(ckpt, "human", "mean_net.0.weight", p).shape[1])
        nets.human = HumanActor(human_dim)
        load_weights(nets.human, ckpt["human"], "human actor", p)
        body = ckpt["normalizer"].get("human") if isinstance(ckpt["normalizer"], dict) else None
        body_dim = int(body["mean"].shape[0]) if isinstance(body, dict) and "mean" in body else human_dim
        nets.human_rms = _normaliser(ckpt, "human", (body_dim,), p)
        if ckpt["normalizer"].get("human_exo_torque") is not None:
            nets.human_exo_torque_rms = _normaliser(ckpt, "human_exo_torque", (2,), p)
        widened = 2 if nets.human_exo_torque_rms is not None else 0
        if human_dim != body_dim + widened:
            raise CheckpointError(f"{p}: the human actor takes {human_dim} inputs but its normalisers cover "
                                  f"{body_dim + widened}")
    if "exo" in parts and ckpt["exo"] is not None:
        nets.exo = ExoActor(symmetric=exo_is_symmetric(ckpt["exo"]))
        load_weights(nets.exo, ckpt["exo"], "exo actor", p)
        nets.exo_rms = _normaliser(ckpt, "exo", (EXO_OBS_DIM,), p)
    if "critic" in parts and ckpt["critic"] is not None:
        critic_dim = int(_weights(ckpt, "critic", "net.0.weight", p).shape[1])
        nets.critic = Critic(critic_dim)
        load_weights(nets.critic, ckpt["critic"], "critic", p)
        nets.critic_rms = _normaliser(ckpt, "critic", (critic_dim,), p)
    for net in (nets.human, nets.exo, nets.critic):
        if net is not None:
            net.eval()
    return nets


def load_networks(path: str | os.PathLike, expected_stage: int | tuple[int, ...] = (1, 2, 3, 4),
                  parts: Sequence[str] = PARTS) -> CheckpointNetworks:
    """``smat.train.load_checkpoint`` (weights_only, stage and version checked), then ``networks_from_checkpoint``."""
    return networks_from_checkpoint(load_checkpoint(path, expected_stage), path, parts)
