"""SMAT Stage 4 -- human-exoskeleton co-adaptation (paper Sec. II-B, Algorithm 1 lines 21-28).

Both actors learn together against the shared critic: the human pi_h (loaded from Stage 2, unchanged by
Stage 3), now unfrozen and seeing the exo torques, and the exo pi_e (loaded from Stage 3) at the full
X8-25 torque, tau_max = 25 N m. PPO as Table II: lr 3e-5, entropy 0.003.

Algorithm 1:  line 22  tau_max <- 25 N m; load pi_e^(3); unfreeze pi_h^(2)
              lines 23-24  widen pi_h's input by the two current exo torques [u_r, u_l]: the Stage 2
                     weights are kept, the weights of the 2 new inputs are random (--widen-init zero: zero)
              line 25  reward: r_exo^(4) (Eq. 5) replaces r_exo^(3), r_delta_tau (Eq. 6) is added
              lines 26-28  roll out with (pi_h, pi_e); update (pi_h, pi_e, V_psi) with PPO (paper: ~66 M)
Reward terms switched on (Table I, Stage 4): r_fwd 1.5, r_muscle 0.15, r_delta_a 0.05, r_hip_act 5.0,
r_exo = r_exo^(4) 4.0, r_delta_tau 1.0, r_qpos/r_qvel 1.0 with the hip-flexion imitation weights zero,
r_constraint 0.5, r_foot 0.3.

The paper's four configurable dimensions are options here: actor learning (--learn-human, --learn-exo),
parameter freezing (--freeze-human, --freeze-exo), observation widening (--widen-human-obs,
--widen-init) and reward activation (--weights TERM WEIGHT ...).

Two actors, one PPO ratio. Both actors act in the same step and are scored by one team reward through
one shared critic, so each transition has one advantage, estimated for the joint action
a = (a_h, a_e) drawn from pi(a|s) = pi_h(a_h|o_h) pi_e(a_e|o_e). The ratio is that of the joint policy,
exp(delta log pi_h + delta log pi_e) over the actors that learn, and approx_kl is the joint policy's KL
(the sum of the two actors' KLs, both also logged). Clipping the joint ratio bounds the change of the
action distribution the shared advantage was measured under; per-actor ratios (MAPPO style) would each
assume the other actor fixed and let the joint policy move up to (1 + clip)^2 per update.

Run:
    python stage4_coadapt.py --load stage3.pt                         # the paper's budget (~66 M steps)
    python stage4_coadapt.py --load stage3.pt --total-timesteps 131072
    python stage4_coadapt.py --load stage3.pt --backend warp          # MuJoCo Warp on the GPU
    python stage4_coadapt.py --resume                                 # continue an interrupted run from --save
Ctrl-C (or SIGTERM) stops at the next safe point and saves the last finished iteration for --resume.
Ablations (paper Fig. 5), each from the same script:
    python stage4_coadapt.py --load stage2.pt --seed 1 --save stage4_no_stage3_seed1.pt   # (x3 seeds)
    python stage4_coadapt.py --load stage2.pt --weights r_exo 0 --save stage4_no_rexo.pt
    (Stage 3 only: evaluate stage3.pt itself.)
Given a Stage 2 checkpoint, pi_e starts from scratch (the "Stage 4 without Stage 3" ablation).

Outputs: the checkpoint (--save, default stage4.pt), runs/<run-name>/ (TensorBoard, progress.csv,
learning_curve.png).
Evaluate: python evaluate.py sim --stage2 stage2.pt --stage4 stage4.pt
"""

import dataclasses
import hashlib
import os
import random
import sys
import time
from dataclasses import dataclass, field
from typing import Literal, Optional

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
import tyro
from torch.distributions.normal import Normal

import smat_env

STAGE = 4


@dataclass
class Args:
    preset: str = "paper"
    """named setting (smat_env.PRESETS): paper = Tables I-II (every default below), fast = the CPU setting,
    recipe = from zero to the verdict (docs/recipe.md); explicit flags override the preset's values"""
    exp_name: str = "stage4_coadapt"
    """name of this experiment (prefix of the run directory)"""
    seed: int = 1
    """seed of the experiment (network init, env resets)"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True` and deterministic algorithms"""
    load: str = "stage3.pt"
    """checkpoint to start from: Stage 3 (SMAT) or Stage 2 (the ablation without Stage 3)"""
    total_timesteps: int = 66_000_000
    """total environment (control) steps of this stage, all processes together (paper: ~66 M)"""
    learning_rate: float = 3e-5
    """Adam learning rate (Table II, Stages 2-4)"""
    num_envs: Optional[int] = None
    """parallel environments, all processes together (None: Table II's 32 on cpu, 4096 worlds on warp)"""
    num_steps: Optional[int] = None
    """rollout steps per environment per PPO iteration (None: Table II's 2048 on cpu, 16 on warp; either
    way the paper's 65,536 samples per iteration)"""
    anneal_lr: bool = False
    """linearly anneal the learning rate to 0 (the paper does not say; off)"""
    lr_schedule: Literal["constant", "adaptive"] = "constant"
    """constant: --learning-rate throughout; adaptive: after every minibatch x1.5 when approx_kl < desired_kl / 2,
    /1.5 when > 2 desired_kl, within [1e-5, 1e-2] (rsl_rl's rule; the rate is kept in the optimizer state)"""
    desired_kl: float = 0.01
    """the approximate KL per minibatch that --lr-schedule adaptive aims at"""
    gamma: float = 0.99
    """discount factor gamma"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    minibatch_size: int = 16384
    """samples per minibatch, all processes together (Table II: 16384, i.e. 4 minibatches)"""
    update_epochs: int = 20
    """epochs over the batch per PPO iteration"""
    norm_adv: bool = True
    """normalise advantages per minibatch"""
    clip_coef: float = 0.15
    """surrogate clipping coefficient"""
    clip_vloss: bool = False
    """clip the value loss like the policy (off: plain squared error)"""
    ent_coef: float = 0.003
    """entropy coefficient (Table II: 0.003 in Stages 3-4)"""
    vf_coef: float = 0.5
    """value-loss coefficient"""
    max_grad_norm: float = 0.5
    """gradient clipping norm"""
    target_kl: Optional[float] = 0.01
    """stop the epochs of an iteration once the approximate KL exceeds this (None: never)"""
    learn_human: bool = True
    """actor learning: pi_h's log-probability and entropy enter the PPO objective"""
    learn_exo: bool = True
    """actor learning: pi_e's log-probability and entropy enter the PPO objective"""
    freeze_human: bool = False
    """parameter freezing: pi_h's weights and normaliser stay bitwise fixed (left out of the optimizer)"""
    freeze_exo: bool = False
    """parameter freezing: pi_e's weights and normaliser stay bitwise fixed (left out of the optimizer)"""
    widen_human_obs: bool = True
    """observation widening: append the current exo torques [u_r, u_l] to pi_h's input"""
    widen_init: Literal["random", "zero"] = "random"
    """initial weights of the two new human inputs: random (the paper) or zero (old outputs unchanged)"""
    exo_log_std_init: float = -0.5
    """initial log std of pi_e when it starts from scratch (ablation from Stage 2)"""
    exo_symmetric_forward: Optional[bool] = None
    """one exo network for both legs, the left leg's command from the mirrored observation (Stage 3's flag);
    None: as the loaded pi_e is built (from Stage 2: off); a value that differs from the loaded pi_e is an error"""
    exo_log_std: Optional[float] = -1.6
    """set pi_e's log std to this at the start of Stage 4 (std 0.2; None: keep Stage 3's, 0.61 at first).
    r_delta_tau punishes the sampled command noise, ~4 sigma^2 dt per step: at std 0.61 it costs more than
    r_exo^(4) can pay (the paper does not say; measured in the README, fidelity choices)"""
    reward_scale_from_load: bool = True
    """start the reward scaling from Stage 3's statistics (the scale the loaded critic's values are in)
    instead of restarting it at 1 (--no-reward-scale-from-load; measured in the README, fidelity choices)"""
    obs_clip: float = 10.0
    """normalised observations are clipped to +-obs_clip"""
    weights: dict[str, float] = field(default_factory=dict)
    """reward activation: Table I weight overrides, e.g. --weights r_exo 0 (the ablation without r_exo^(4))"""
    reference: Optional[str] = None
    """reference gait file (.csv/.npz); default: assets/reference_gait.csv (Fukuchi et al. 2018)"""
    max_episode_steps: int = 1000
    """episode truncation (control steps, 50 Hz)"""
    tau_max_nm: float = 25.0
    """exo torque limit tau_max (N m): torque = u * tau_max (Algorithm 1 line 22: the X8-25 peak, 25 N m)"""
    exo_torque_scale: float = 1.0
    """fraction of the commanded exo torque applied, in [0, 1] (1: the paper). 0 = the torque-zero control: the
    device worn, pi_e run, observed and rewarded on its command u, no torque at the hips; with --weights r_exo 0
    r_delta_tau 0 as well, the reward-neutral control. The device effect is SMAT minus a control (docs/effect.md).
    Not in the paper"""
    exo_reward: Literal["stage3", "stage4"] = "stage4"
    """which exo reward fills the r_exo slot: stage3 (Eq. 4) or stage4 (Eq. 5); this stage: Eq. 5, r_exo^(4)"""
    env: dict[str, float] = field(default_factory=dict)
    """other numeric StageConfig settings, e.g. --env min_mean_speed_m_s 0 (smat_env.StageConfig lists them)"""
    backend: Literal["cpu", "warp"] = "cpu"
    """simulator: cpu (MuJoCo, worker processes; the reference) or warp (MuJoCo Warp, all worlds on --device)"""
    device: Optional[str] = None
    """torch device of the learner and, with warp, of the simulation (None: cuda for warp if a GPU exists)"""
    human_excitation: Optional[str] = None
    """pi_h's action-to-excitation map (clip or sigmoid, smat_env.muscle_excitation); None: the loaded
    checkpoint's, which is the only valid choice (a different one is refused)"""
    human_log_std_min: Optional[float] = None
    """lower bound of pi_h's log std, applied after every optimizer step (None: unbounded)"""
    human_log_std_max: Optional[float] = None
    """upper bound of pi_h's log std (None: unbounded)"""
    human_effort_coef: float = 0.0
    """coefficient of an effort penalty on pi_h's mean excitations, added to the PPO loss: coef x the mean of
    muscle_excitation(mean action) over muscles and samples (0: off, the paper). Not in the paper: r_muscle
    reaches pi_h only through the sampled noise, which moves a mean in a muscle's saturated range not at all"""
    save: str = "stage4.pt"
    """checkpoint path written by this stage"""
    overwrite: bool = False
    """replace an existing --save with a fresh run (otherwise an existing one needs --resume)"""
    save_every: int = 1
    """write the checkpoint every this many PPO iterations (and at the end)"""
    keep_every: int = 5
    """also keep a copy <save stem>_<step>.pt every this many iterations, listed in <save stem>_kept.json with
    its exo saturation and the last copy before saturation (the authors' rule; 0: keep none)"""
    saturation_frac: float = 0.2
    """a kept checkpoint counts as saturated when more than this fraction of pi_e's deterministic commands on its
    rollout's states have |u| >= 0.95 (smat_env.SATURATED_U)"""
    resume: bool = False
    """continue an interrupted run from the checkpoint at --save"""
    run_dir: str = "runs"
    """directory for TensorBoard event files and progress.csv"""
    learning_curve: bool = True
    """draw learning_curve.png beside progress.csv (every ~2 min and at the end); off: progress.csv and TensorBoard
    only"""
    run_name: Optional[str] = None
    """this run's folder under --run-dir (None: exp_name__seed__unix-time; with --resume, the checkpoint's, so
    its progress.csv continues)"""
    env_workers: Optional[int] = None
    """environment worker processes per training process (None: CPU cores / local processes; 0: in-process)"""
    torch_threads: Optional[int] = None
    """torch threads for the PPO update (None: CPU cores / local processes)"""


# ------------------------------------------------------------------------------------------------------
# Networks (paper Sec. II-A): human actor [256, 128], exo actor [128, 64], shared critic [256, 128]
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


# ------------------------------------------------------------------------------------------------------
# Running statistics (observation normalisation and reward scaling), identical on every process
# ------------------------------------------------------------------------------------------------------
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
# GAE with terminations and truncations (same-step autoreset)
# ------------------------------------------------------------------------------------------------------
def compute_gae(rewards, values, next_value, terminated, truncated, final_values, gamma, gae_lambda):
    """Advantages and returns for a (T, N) rollout.

    values[t] = V(s_t); next_value = V(s_T) after the last step. At a truncation the episode's true next
    state is final_obs, so V(final_obs) (``final_values[t]``) bootstraps it; at a termination the next value
    is 0. The advantage recursion never crosses an episode boundary (terminated or truncated).
    """
    num_steps = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    lastgaelam = torch.zeros_like(next_value)
    for t in reversed(range(num_steps)):
        following = next_value if t == num_steps - 1 else values[t + 1]
        next_v = torch.where(truncated[t] > 0, final_values[t], following) * (1.0 - terminated[t])
        delta = rewards[t] + gamma * next_v - values[t]
        episode_continues = 1.0 - torch.maximum(terminated[t], truncated[t])
        lastgaelam = delta + gamma * gae_lambda * episode_continues * lastgaelam
        advantages[t] = lastgaelam
    return advantages, advantages + values


# ------------------------------------------------------------------------------------------------------
# Distributed helpers (torchrun: one process per RANK, gloo on CPU, nccl on GPUs)
# ------------------------------------------------------------------------------------------------------
def average_gradients(params: list[nn.Parameter], world: int) -> None:
    if world > 1:
        for p in params:
            if p.grad is not None:
                dist.all_reduce(p.grad)
                p.grad /= world


def global_mean(x: torch.Tensor, world: int) -> torch.Tensor:
    if world > 1:
        x = x.clone()
        dist.all_reduce(x)
        x /= world
    return x


def broadcast_parameters(modules: list[nn.Module], world: int) -> None:
    if world > 1:
        for m in modules:
            for p in m.parameters():
                dist.broadcast(p.data, src=0)


# ------------------------------------------------------------------------------------------------------
# Stage hand-off
# ------------------------------------------------------------------------------------------------------
def revive_constant_critic_inputs(critic: Critic, critic_rms: RunningMeanStd, threshold: float = 1e-6) -> int:
    """Critic inputs that never varied in the previous stage (variance < threshold, e.g. the exo commands
    before Stage 3 or tau_max) get fresh statistics and zero first-layer weights, so V starts exactly as
    trained and learns to use them now instead of seeing them jump to +-obs_clip. Returns their number."""
    constant = critic_rms.var < threshold
    critic_rms.mean[constant] = 0.0
    critic_rms.var[constant] = 1.0
    with torch.no_grad():
        critic.net[0].weight[:, constant] = 0.0
    return int(constant.sum())


def widen_human_actor(old: HumanActor, extra_inputs: int, init: str) -> HumanActor:
    """Algorithm 1 lines 23-24: a pi_h with ``extra_inputs`` more inputs (appended last). Every old weight is
    copied; the new first-layer columns are drawn like a fresh layer's (``random``) or set to ``zero``."""
    old_dim = old.mean_net[0].in_features
    new = HumanActor(old_dim + extra_inputs)
    with torch.no_grad():
        new.load_state_dict({k: v for k, v in old.state_dict().items() if k != "mean_net.0.weight"}, strict=False)
        new.mean_net[0].weight[:, :old_dim] = old.mean_net[0].weight
        if init == "zero":
            new.mean_net[0].weight[:, old_dim:] = 0.0
    return new


if __name__ == "__main__":
    # --preset fills the defaults, then the flags given override them
    argv = smat_env.merge_dict_flags(sys.argv[1:])  # --env a 1 --env b 2 -> --env a 1 b 2 (tyro keeps the last)
    smat_env.print_doc_on_help(__doc__, argv)  # --help: this docstring line by line, then tyro's options
    args = tyro.cli(Args, default=smat_env.preset_args(Args, STAGE, argv), args=argv, description="")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
    # every argument is checked here, before any slow work: a bad value is one line and exit status 2
    sizes = smat_env.check_training_args(args, STAGE, world)
    batch_size, local_envs, local_minibatch = sizes["batch_size"], sizes["local_envs"], sizes["local_minibatch"]
    num_iterations = sizes["num_iterations"]
    for name in ("human", "exo"):
        if getattr(args, f"learn_{name}") and getattr(args, f"freeze_{name}"):
            smat_env.usage_error(f"--learn-{name} and --freeze-{name} contradict each other: a frozen actor "
                                 f"cannot learn")
    if not (args.learn_human or args.learn_exo):
        smat_env.usage_error("neither actor learns: set --learn-human and/or --learn-exo")
    device = torch.device(smat_env.resolve_device(args.backend, args.device, local_rank))
    if device.type == "cuda":
        torch.cuda.set_device(device)  # nccl and CUDA graphs use the current device: this process's GPU
    if world > 1:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    update_threads = args.torch_threads or max(1, cores // local_world)
    env_workers = args.env_workers if args.env_workers is not None else max(1, cores // local_world)

    # seeding: identical networks on every process, different environments
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic

    body_dim = smat_env.HUMAN_OBS_DIM  # the Stage 1-3 part of the human observation
    human_dim = body_dim + (2 if args.widen_human_obs else 0)
    stop = smat_env.StopRequest()  # Ctrl-C / SIGTERM: stop at the next safe point instead of dying mid-write

    # Algorithm 1 line 22: load pi_h^(2), pi_e^(3) and V_psi; unfreeze pi_h (tau_max: the env below)
    resuming = args.resume and os.path.exists(args.save)
    with smat_env.exit_on_checkpoint_error():  # a wrong or damaged checkpoint: one clear line
        source = args.save if resuming else args.load
        ckpt = smat_env.load_checkpoint(source, expected_stage=(4,) if resuming else (2, 3))
        loaded_from = smat_env.loaded_from(ckpt, args.load, resuming)  # recorded in this run's checkpoints
        # the loaded policy's environment: its excitation map and the --env settings a preset changes
        args.human_excitation = smat_env.human_excitation_of(ckpt, args.human_excitation, source)
        smat_env.inherit_env_settings(args, ckpt, source, sizes["env_flags"])
        args.exo_symmetric_forward = smat_env.exo_symmetric_of(ckpt, args.exo_symmetric_forward, source)
        if resuming:
            smat_env.check_resume_args(args, ckpt, source)
        human = HumanActor(human_dim if resuming else body_dim)
        smat_env.load_weights(human, ckpt["human"], "human actor", source)
        human_rms = RunningMeanStd((body_dim,), clip=args.obs_clip, device=device)
        human_rms.load_state_dict(ckpt["normalizer"]["human"])
        critic = Critic()
        smat_env.load_weights(critic, ckpt["critic"], "critic", source)
        critic_rms = RunningMeanStd((smat_env.CRITIC_OBS_DIM,), clip=args.obs_clip, device=device)
        critic_rms.load_state_dict(ckpt["normalizer"]["critic"])
        torque_rms = RunningMeanStd((human_dim - body_dim,), clip=args.obs_clip, device=device)  # own statistics
        exo = ExoActor(args.exo_log_std_init, args.exo_symmetric_forward)
        exo_rms = RunningMeanStd((smat_env.EXO_OBS_DIM,), clip=args.obs_clip, device=device)
        if ckpt["exo"] is not None:
            smat_env.load_weights(exo, ckpt["exo"], "exo actor", source)
            exo_rms.load_state_dict(ckpt["normalizer"]["exo"])
    # the banner once the checkpoint has loaded: a wrong checkpoint or flag is the only line printed, and the
    # banner shows the settings inherited from it
    if rank == 0:
        learners = " + ".join([n for n, on in (("pi_h", args.learn_human), ("pi_e", args.learn_exo)) if on] + ["V_psi"])
        print(f"Stage {STAGE} (co-adaptation, tau_max {args.tau_max_nm:g} N m): {learners} learn"
              f"{', pi_h frozen' if args.freeze_human else ''} | {num_iterations * batch_size:,} steps = "
              f"{num_iterations} iterations of {args.num_envs} envs x {args.num_steps} steps | backend "
              f"{args.backend}" + (f" ({env_workers} env workers)" if args.backend == "cpu" else "")
              + f", learner on {device} | {world} process(es) | {smat_env.preset_summary(args, Args)}", flush=True)
    if args.resume and not resuming and rank == 0:
        print(f"--resume: no checkpoint at --save {args.save}; starting from --load {args.load}", flush=True)
    if ckpt["exo"] is None and rank == 0:
        print(f"{args.load} is a Stage {ckpt['stage']} checkpoint: pi_e starts from scratch (ablation without "
              f"Stage 3)")
    human.to(device)
    exo.to(device)
    critic.to(device)
    return_rms = RunningMeanStd((), device=device)  # reward scaling restarts: the reward scale changed with the stage
    if resuming:
        if ckpt["normalizer"]["human_exo_torque"] is not None:
            torque_rms.load_state_dict(ckpt["normalizer"]["human_exo_torque"])
        return_rms.load_state_dict(ckpt["normalizer"]["reward"])
    else:
        revived = revive_constant_critic_inputs(critic, critic_rms)
        # Algorithm 1 lines 23-24: widen pi_h's input by the exo torques (on the CPU: the same random new
        # weights whatever the device)
        if human_dim > body_dim:
            human = widen_human_actor(human.cpu(), human_dim - body_dim, args.widen_init).to(device)
        if args.reward_scale_from_load and ckpt["stage"] == 3:  # the critic's values are on Stage 3's scale
            return_rms.load_state_dict(ckpt["normalizer"]["reward"])
        if args.exo_log_std is not None:  # less command noise for r_delta_tau to punish (README, fidelity)
            with torch.no_grad():
                exo.log_std.fill_(args.exo_log_std)
        if rank == 0:
            scale = f"from {args.load}" if args.reward_scale_from_load and ckpt["stage"] == 3 else "restarted"
            print(f"loaded {args.load}: pi_h input {body_dim} -> {human_dim}, {revived} critic inputs revived, "
                  f"reward scale {scale}, pi_e std {exo.log_std.exp().mean().item():.2f}", flush=True)

    learning = [m for m, frozen in ((human, args.freeze_human), (exo, args.freeze_exo)) if not frozen]
    for m, frozen in ((human, args.freeze_human), (exo, args.freeze_exo)):
        m.requires_grad_(not frozen)
    params = [p for m in learning for p in m.parameters()] + list(critic.parameters())
    optimizer = torch.optim.Adam(params, lr=args.learning_rate, eps=1e-5)
    global_step, start_iteration = 0, 1
    if resuming:
        if ckpt["optimizer"] is not None:  # None: a finished copy kept small; no iteration is left
            optimizer.load_state_dict(ckpt["optimizer"])
        if ckpt.get("rng") is not None:  # sampling and minibatch order continue where they were
            torch.set_rng_state(ckpt["rng"]["torch"])
            if ckpt["rng"].get("cuda") is not None and device.type == "cuda":
                torch.cuda.set_rng_state(ckpt["rng"]["cuda"], device)
        args.run_name = args.run_name or ckpt["args"].get("run_name")
        args.load = ckpt["args"].get("load", args.load)  # the resumed run's own --load, not this invocation's
        global_step = int(ckpt["global_step"])
        start_iteration = global_step // batch_size + 1
        if rank == 0:
            print(f"resuming {args.save} at global step {global_step} (iteration {start_iteration})")
    # Algorithm 1 lines 22-25: tau_max 25 N m; the exo torques in pi_h's observation; r_exo^(4) (Eq. 5) replaces
    # r_exo^(3), r_delta_tau (Eq. 6) is added
    env_overrides = dict(weights=args.weights, max_episode_steps=args.max_episode_steps,
                         reference_path=args.reference, tau_max_nm=args.tau_max_nm, exo_reward=args.exo_reward,
                         exo_torque_scale=args.exo_torque_scale, human_obs_exo_torque=args.widen_human_obs, **args.env)
    envs = smat_env.make_vec_env(STAGE, local_envs, seed=args.seed + 1000 * rank, num_workers=env_workers,
                                 backend=args.backend, device=device, **env_overrides)
    if envs.single_observation_space["human"].shape[0] != human_dim:
        raise RuntimeError("the environment's human observation does not match pi_h's input")
    broadcast_parameters([human, exo, critic], world)

    args.run_name = args.run_name or f"{args.exp_name}__{args.seed}__{int(time.time())}"
    logger = smat_env.RunLogger(os.path.join(args.run_dir, args.run_name), vars(args), num_iterations,
                                start_iteration, continue_at_step=global_step if resuming else None,
                                draw_curve=args.learning_curve
                                ) if rank == 0 else None

    def save_checkpoint(path: str) -> None:
        smat_env.save_checkpoint(path, {
            "version": smat_env.CHECKPOINT_VERSION, "stage": STAGE,
            "human": human.state_dict(), "exo": exo.state_dict(), "critic": critic.state_dict(),
            "normalizer": {"human": human_rms.state_dict(),
                           "human_exo_torque": torque_rms.state_dict() if human_dim > body_dim else None,
                           "exo": exo_rms.state_dict(), "critic": critic_rms.state_dict(),
                           "reward": return_rms.state_dict()},
            "args": dataclasses.asdict(args), "global_step": global_step, "optimizer": optimizer.state_dict(),
            "loaded_from": loaded_from, "pick": None,  # no walk checks: a fixed length (smat.walking)
            "rng": {"torch": torch.get_rng_state(),
                    "cuda": torch.cuda.get_rng_state(device) if device.type == "cuda" else None},
        })
        stop.resume_hint = f"{path} holds {global_step:,} steps; continue with --resume"

    def normalize_human(x: torch.Tensor) -> torch.Tensor:
        """pi_h's input: the body part with the Stage 1-3 statistics, the exo torques with their own."""
        body = human_rms.normalize(x[..., :body_dim])
        return torch.cat([body, torque_rms.normalize(x[..., body_dim:])], -1) if human_dim > body_dim else body

    def to_torch(x) -> torch.Tensor:
        """An env output (NumPy from the CPU backend, already a tensor from Warp) on the learner's device."""
        return torch.as_tensor(x, device=device)

    # rollout storage on the learner's device (normalised observations, as the networks saw them)
    T, N = args.num_steps, local_envs
    obs_human = torch.zeros((T, N, human_dim), device=device)
    obs_exo = torch.zeros((T, N, smat_env.EXO_OBS_DIM), device=device)
    obs_critic = torch.zeros((T, N, smat_env.CRITIC_OBS_DIM), device=device)
    actions_human = torch.zeros((T, N, smat_env.N_MUSCLES), device=device)
    actions_exo = torch.zeros((T, N, 2), device=device)
    logprobs_human = torch.zeros((T, N), device=device)
    logprobs_exo = torch.zeros((T, N), device=device)
    rewards = torch.zeros((T, N), device=device)
    terminateds = torch.zeros((T, N), device=device)
    truncateds = torch.zeros((T, N), device=device)
    values = torch.zeros((T, N), device=device)
    final_values = torch.zeros((T, N), device=device)
    raw_human = torch.zeros((T, N, human_dim), device=device)
    raw_exo = torch.zeros((T, N, smat_env.EXO_OBS_DIM), device=device)
    raw_critic = torch.zeros((T, N, smat_env.CRITIC_OBS_DIM), device=device)
    discounted_return = torch.zeros(N, dtype=torch.float64, device=device)
    raw_returns = torch.zeros((T, N), dtype=torch.float64, device=device)

    phase_cols = smat_env.layout_slices(smat_env.HUMAN_OBS_LAYOUT)["phase_sin_cos"]  # the gait clock in pi_h's input
    saved_step = global_step  # the step count of the checkpoint on disk
    next_obs, _ = envs.reset(seed=args.seed + 1000 * rank + global_step)  # a resumed run: new start states
    next_obs = {k: to_torch(v) for k, v in next_obs.items()}
    start_time = time.time()
    steps_this_run = 0
    # Algorithm 1 lines 26-28: for t = 1 .. T_4, roll out with (pi_h, pi_e); update (pi_h, pi_e, V_psi) with PPO
    for iteration in range(start_iteration, num_iterations + 1):
        if args.anneal_lr:
            optimizer.param_groups[0]["lr"] = (1.0 - (iteration - 1.0) / num_iterations) * args.learning_rate
        torch.set_num_threads(1)  # small inference batches; idle OpenMP threads would steal the env workers' CPU
        episode_log = smat_env.EpisodeLog()
        reward_scale = 1.0 / torch.sqrt(return_rms.var + return_rms.epsilon).float()
        final_values.zero_()
        t_rollout = time.time()
        # Algorithm 1 line 27 (first half): roll out with (pi_h, pi_e)
        for step in range(args.num_steps):
            if stop.requested and world == 1:  # alone: stop now; under torchrun all stop together, below
                break
            raw_human[step], raw_exo[step], raw_critic[step] = next_obs["human"], next_obs["exo"], next_obs["critic"]
            obs_human[step] = normalize_human(next_obs["human"])
            obs_exo[step] = exo_rms.normalize(next_obs["exo"])
            obs_critic[step] = critic_rms.normalize(next_obs["critic"])
            with torch.no_grad():
                pi_h, pi_e = human.dist(obs_human[step]), exo.dist(obs_exo[step])
                action_h, action_e = pi_h.sample(), pi_e.sample()
                logprobs_human[step] = pi_h.log_prob(action_h).sum(-1)
                logprobs_exo[step] = pi_e.log_prob(action_e).sum(-1)
                values[step] = critic(obs_critic[step])
            actions_human[step], actions_exo[step] = action_h, action_e
            next_obs, reward, terminated, truncated, infos = envs.step(
                torch.cat([smat_env.muscle_excitation(action_h, args.human_excitation), action_e], -1))
            next_obs = {k: to_torch(v) for k, v in next_obs.items()}
            reward, terminated, truncated = to_torch(reward), to_torch(terminated), to_torch(truncated)
            raw_returns[step] = discounted_return = discounted_return * args.gamma + reward
            discounted_return = torch.where(terminated | truncated, 0.0, discounted_return)
            rewards[step] = reward.float() * reward_scale
            terminateds[step], truncateds[step] = terminated.float(), truncated.float()
            if "final_obs" in infos:  # bootstrap truncated episodes from the state they were cut at
                with torch.no_grad():
                    v_final = critic(critic_rms.normalize(to_torch(infos["final_obs"]["critic"])))
                final_values[step] = torch.where(truncated, v_final, 0.0)
            episode_log.add(infos)
        if stop.requested_by_any(world, device):  # a half rollout is dropped; the last finished iteration is kept
            break
        global_step += batch_size
        rollout_time = time.time() - t_rollout

        with torch.no_grad():
            next_value = critic(critic_rms.normalize(next_obs["critic"]))
        advantages, returns = compute_gae(rewards, values, next_value, terminateds, truncateds, final_values,
                                          args.gamma, args.gae_lambda)

        # update the running statistics with this rollout (used from the next iteration on); frozen stay fixed
        if not args.freeze_human:
            human_rms.update(raw_human[..., :body_dim])
            if human_dim > body_dim:
                torque_rms.update(raw_human[..., body_dim:])
        if not args.freeze_exo:
            exo_rms.update(raw_exo)
        critic_rms.update(raw_critic)
        return_rms.update(raw_returns)

        # flatten the batch
        b_obs_human = obs_human.reshape(-1, human_dim)
        b_obs_exo = obs_exo.reshape(-1, smat_env.EXO_OBS_DIM)
        b_obs_critic = obs_critic.reshape(-1, smat_env.CRITIC_OBS_DIM)
        b_actions_human = actions_human.reshape(-1, smat_env.N_MUSCLES)
        b_actions_exo = actions_exo.reshape(-1, 2)
        b_logprobs_human, b_logprobs_exo = logprobs_human.reshape(-1), logprobs_exo.reshape(-1)
        b_advantages, b_returns, b_values = advantages.reshape(-1), returns.reshape(-1), values.reshape(-1)

        # Algorithm 1 line 27 (second half): PPO update of (pi_h, pi_e, V_psi), one joint ratio over the actors
        # that learn
        torch.set_num_threads(update_threads)
        t_update = time.time()
        local_batch = b_values.shape[0]
        clipfracs, approx_kl, old_approx_kl = [], torch.zeros(()), torch.zeros(())
        kl_human, kl_exo = torch.zeros(()), torch.zeros(())
        epochs_done = 0
        for epoch in range(args.update_epochs):
            b_inds = torch.randperm(local_batch, device=device)
            for start in range(0, local_batch, local_minibatch):
                mb = b_inds[start:start + local_minibatch]
                logratio = torch.zeros(mb.shape[0], device=device)
                entropy = torch.zeros(mb.shape[0], device=device)
                if args.learn_human:
                    pi_h = human.dist(b_obs_human[mb])
                    logratio_h = pi_h.log_prob(b_actions_human[mb]).sum(-1) - b_logprobs_human[mb]
                    logratio = logratio + logratio_h
                    entropy = entropy + pi_h.entropy().sum(-1)
                if args.learn_exo:
                    pi_e = exo.dist(b_obs_exo[mb])
                    logratio_e = pi_e.log_prob(b_actions_exo[mb]).sum(-1) - b_logprobs_exo[mb]
                    logratio = logratio + logratio_e
                    entropy = entropy + pi_e.entropy().sum(-1)
                newvalue = critic(b_obs_critic[mb])
                ratio = logratio.exp()
                with torch.no_grad():
                    old_approx_kl = global_mean((-logratio).mean(), world)
                    approx_kl = global_mean(((ratio - 1) - logratio).mean(), world)
                    if args.learn_human:
                        kl_human = global_mean(((logratio_h.exp() - 1) - logratio_h).mean(), world)
                    if args.learn_exo:
                        kl_exo = global_mean(((logratio_e.exp() - 1) - logratio_e).mean(), world)
                    clipfracs.append(global_mean(((ratio - 1.0).abs() > args.clip_coef).float().mean(), world))
                mb_adv = b_advantages[mb]
                if args.norm_adv:  # statistics of the global minibatch
                    adv_mean = global_mean(mb_adv.mean(), world)
                    adv_std = global_mean(((mb_adv - adv_mean) ** 2).mean(), world).sqrt()
                    mb_adv = (mb_adv - adv_mean) / (adv_std + 1e-8)
                pg_loss = torch.max(-mb_adv * ratio,
                                    -mb_adv * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)).mean()
                if args.clip_vloss:
                    v_clipped = b_values[mb] + torch.clamp(newvalue - b_values[mb], -args.clip_coef, args.clip_coef)
                    v_loss = 0.5 * torch.max((newvalue - b_returns[mb]) ** 2, (v_clipped - b_returns[mb]) ** 2).mean()
                else:
                    v_loss = 0.5 * ((newvalue - b_returns[mb]) ** 2).mean()
                entropy_loss = entropy.mean()
                loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef
                if args.learn_human and args.human_effort_coef:  # not in the paper (see Args): effort on the means
                    loss = loss + args.human_effort_coef * smat_env.muscle_excitation(
                        pi_h.mean, args.human_excitation).mean()
                optimizer.zero_grad()
                loss.backward()
                average_gradients(params, world)
                nn.utils.clip_grad_norm_(params, args.max_grad_norm)
                optimizer.step()
                if not args.freeze_human and (args.human_log_std_min is not None or args.human_log_std_max is not None):
                    human.log_std.data.clamp_(args.human_log_std_min, args.human_log_std_max)
                if args.lr_schedule == "adaptive":  # the same KL (global mean) on every process: same rate
                    lr, kl = optimizer.param_groups[0]["lr"], approx_kl.item()
                    if kl > 2.0 * args.desired_kl:
                        optimizer.param_groups[0]["lr"] = max(lr / 1.5, 1e-5)
                    elif kl < args.desired_kl / 2.0:
                        optimizer.param_groups[0]["lr"] = min(lr * 1.5, 1e-2)
            epochs_done = epoch + 1
            if args.target_kl is not None and approx_kl.item() > args.target_kl:
                break
        update_time = time.time() - t_update

        var_y = torch.var(b_returns)
        explained_var = (np.nan if var_y.item() == 0 else (1 - torch.var(b_returns - b_values) / var_y).item())
        steps_this_run += batch_size
        sps = int(steps_this_run / (time.time() - start_time))
        if logger is not None:
            stats = {
                "charts/learning_rate": optimizer.param_groups[0]["lr"], "charts/SPS": sps,
                "charts/rollout_seconds": rollout_time, "charts/update_seconds": update_time,
                "losses/value_loss": v_loss.item(), "losses/policy_loss": pg_loss.item(),
                "losses/entropy": entropy_loss.item(), "losses/old_approx_kl": old_approx_kl.item(),
                "losses/approx_kl": approx_kl.item(), "losses/approx_kl_human": kl_human.item(),
                "losses/approx_kl_exo": kl_exo.item(), "losses/clipfrac": torch.stack(clipfracs).mean().item(),
                "losses/explained_variance": explained_var, "losses/epochs": epochs_done,
                "exo/mean_abs_u": actions_exo.clamp(-1, 1).abs().mean().item(),
            }
            with torch.no_grad():  # where pi_e's mean sits: past |mean| 1 the clip hides it from the reward
                exo_mean = exo.dist(b_obs_exo).mean
            stats["exo/mean_abs_mean"] = exo_mean.abs().mean().item()
            # saturation made visible (the authors' rule: keep the last checkpoint before the exo saturates)
            stats.update(smat_env.exo_saturation(exo_mean.cpu(), raw_human[..., phase_cols].reshape(-1, 2).cpu()))
            stats.update(episode_log.pop_statistics())
            logger.log(global_step, iteration, stats)
        # save pi_h and pi_e of Stage 4 (Algorithm 1 ends with the loop), also when stopped
        stopping = stop.requested and world == 1  # under torchrun: at the next rollout's end, all processes
        if rank == 0 and (iteration % args.save_every == 0 or iteration == num_iterations or stopping):
            save_checkpoint(args.save)
            saved_step = global_step
            if args.keep_every and (iteration % args.keep_every == 0 or iteration == num_iterations):
                kept = smat_env.keep_checkpoint(args.save, global_step, stats["exo/saturated_frac"],
                                                args.saturation_frac)
                print(f"kept a copy at {global_step:,} steps (saturated fraction {stats['exo/saturated_frac']:.3f}); "
                      f"last before saturation: {kept['last_unsaturated']}", flush=True)
        if stopping:
            break

    envs.close()
    if logger is not None:
        logger.close()
    if stop.requested:
        if rank == 0 and global_step > saved_step:  # stopped mid-rollout with an unsaved finished iteration
            save_checkpoint(args.save)
        if rank == 0:
            print(f"stopped by {stop.name}: " + (f"{args.save} holds the last finished iteration ({global_step:,} "
                  f"steps); continue with --resume" if global_step else "no iteration had finished, nothing saved"),
                  flush=True)
        if world > 1:
            dist.destroy_process_group()
        raise SystemExit(stop.exit_code)
    if rank == 0:
        print(f"saved {args.save} (stage {STAGE}, {global_step} steps)")
    if world > 1:  # data parallelism must leave every process with the same parameters
        flat = torch.cat([p.detach().flatten().cpu() for p in params]).numpy().tobytes()
        print(f"rank {rank}: parameter digest {hashlib.sha256(flat).hexdigest()[:16]}", flush=True)
        dist.destroy_process_group()
