"""SMAT Stage 2 -- the human adapts to the added exoskeleton mass (paper Sec. II-B, Algorithm 1 lines 8-13).

The exoskeleton structure (5.94 kg: pelvis frame + two thigh links, assets/hip_exo.xml) is attached to the
musculoskeletal model with its torque limit set to zero, so no assistance acts whatever the command. The
Stage 1 human pi_h and the shared critic V_psi continue learning with the Stage 1 reward; the observation
and action sizes of pi_h are unchanged (the env's two exo commands are sent as zeros: pi_e does not exist
yet). PPO as Table II: lr 3e-5, entropy 0.001.

Algorithm 1:  line 9  attach the exoskeleton (mass/inertia added); load pi_h^(1); exo torque limit 0
              lines 10-12  roll out with pi_h; update (pi_h, V_psi) with PPO, T_2 steps (paper: ~160 M)
              line 13  save pi_h^(2)  -> stage2.pt
Reward terms switched on (Table I, Stage 2, as Stage 1): r_fwd 0.8, r_muscle 0.01, r_delta_a 0.005,
r_qpos 1.0, r_qvel 1.0. All other terms have weight 0.

Run:
    python stage2_mass.py --load stage1.pt                        # the paper's budget (160 M steps)
    python stage2_mass.py --load stage1.pt --total-timesteps 131072
    python stage2_mass.py --load stage1.pt --preset recipe --seed 2   # the recipe's Stage 2: walk checks, the pick
    python stage2_mass.py --load stage1.pt --backend warp     # MuJoCo Warp on the GPU
    torchrun --nproc-per-node 2 stage2_mass.py --load stage1.pt ...
    python stage2_mass.py --resume                                # continue an interrupted run from --save
    python stage2_mass.py --load stage2.pt --weights r_qpos 3.0 --save stage2_b.pt   # a new run from a Stage 2
Ctrl-C (or SIGTERM) stops at the next safe point and saves the last finished iteration for --resume.
Next: python stage3_exo.py --load stage2.pt

Outputs: the checkpoint (--save, default stage2.pt), runs/<run-name>/ (TensorBoard, progress.csv,
learning_curve.png).
PPO as in stage1_gait.py (cleanRL's ppo_continuous_action.py); the reward scaling restarts in every stage.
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

STAGE = 2


@dataclass
class Args:
    preset: str = "paper"
    """named setting (smat_env.PRESETS): paper = Tables I-II (every default below), fast = the CPU setting,
    recipe = from zero to the verdict (docs/recipe.md); explicit flags override the preset's values"""
    exp_name: str = "stage2_mass"
    """name of this experiment (prefix of the run directory)"""
    seed: int = 1
    """seed of the experiment (network init, env resets)"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True` and deterministic algorithms"""
    load: str = "stage1.pt"
    """checkpoint to start from: Stage 1 (Algorithm 1 line 9), or Stage 2 to start a new Stage 2 run from its
    pi_h and V_psi (a fork with other settings, e.g. --weights, which --resume refuses to change)"""
    total_timesteps: int = 160_000_000
    """total environment (control) steps of this stage, all processes together (paper: ~160 M)"""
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
    ent_coef: float = 0.001
    """entropy coefficient"""
    vf_coef: float = 0.5
    """value-loss coefficient"""
    max_grad_norm: float = 0.5
    """gradient clipping norm"""
    target_kl: Optional[float] = 0.01
    """stop the epochs of an iteration once the approximate KL exceeds this (None: never)"""
    obs_clip: float = 10.0
    """normalised observations are clipped to +-obs_clip"""
    weights: dict[str, float] = field(default_factory=dict)
    """reward activation: Table I weight overrides, e.g. --weights r_qvel 0.5"""
    reference: Optional[str] = None
    """reference gait file (.csv/.npz); default: assets/reference_gait.csv (Fukuchi et al. 2018)"""
    max_episode_steps: int = 1000
    """episode truncation (control steps, 50 Hz)"""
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
    walk_check_every: int = 0
    """every this many PPO iterations, the deterministic pi_h walks --walk-check-episodes episodes of 10 s from the
    starts reserved for picking (smat.walking; never the benchmark's), printed and kept in the checkpoint and in
    walk_checks.json in the run folder (0: off, the paper)"""
    walk_check_episodes: int = 10
    """episodes per walk check"""
    walk_check_seed: int = smat_env.PICK_STARTS_SEED
    """first start (env seed) of a walk check; its episodes use seeds walk_check_seed .. + walk_check_episodes - 1"""
    stop_when_walks: bool = False
    """the recipe's pick rule: end the stage at the first walk check that meets every walking line (>= 90 %
    walk 10 s with >= 7 heel strikes per leg, 1.25 +- 0.15 m/s, mean activation <= 0.25), so --save is the
    picked copy; a --resume of a picked run does nothing (needs --walk-check-every)"""
    save: str = "stage2.pt"
    """checkpoint path written by this stage"""
    overwrite: bool = False
    """replace an existing --save with a fresh run (otherwise an existing one needs --resume)"""
    save_every: int = 1
    """write the checkpoint every this many PPO iterations (and at the end)"""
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
# Networks (paper Sec. II-A): human actor [256, 128], shared critic [256, 128]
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
    """Critic inputs that never varied in the previous stage (variance < threshold, e.g. the exo-attached
    flag before Stage 2) get fresh statistics and zero first-layer weights, so V starts exactly as trained
    and learns to use them now instead of seeing them jump to +-obs_clip. Returns their number."""
    constant = critic_rms.var < threshold
    critic_rms.mean[constant] = 0.0
    critic_rms.var[constant] = 1.0
    with torch.no_grad():
        critic.net[0].weight[:, constant] = 0.0
    return int(constant.sum())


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

    human_dim = smat_env.HUMAN_OBS_DIM
    stop = smat_env.StopRequest()  # Ctrl-C / SIGTERM: stop at the next safe point instead of dying mid-write

    # Algorithm 1 line 9: load pi_h^(1) (and V_psi); the exo is attached by the Stage 2 env below
    resuming = args.resume and os.path.exists(args.save)
    with smat_env.exit_on_checkpoint_error():  # a wrong or damaged checkpoint: one clear line
        ckpt = smat_env.load_checkpoint(args.save if resuming else args.load,
                                        expected_stage=(2,) if resuming else (1, 2))
        source = args.save if resuming else args.load
        loaded_from = smat_env.loaded_from(ckpt, args.load, resuming)  # recorded in this run's checkpoints
        forked_at = int(ckpt["global_step"]) if not resuming and ckpt["stage"] == 2 else None
        # the loaded policy's environment: its excitation map and the --env settings a preset changes
        args.human_excitation = smat_env.human_excitation_of(ckpt, args.human_excitation, source)
        smat_env.inherit_env_settings(args, ckpt, source, sizes["env_flags"])
        if resuming:
            smat_env.check_resume_args(args, ckpt, source)
        human = HumanActor(human_dim)
        smat_env.load_weights(human, ckpt["human"], "human actor", source)
        human_rms = RunningMeanStd((human_dim,), clip=args.obs_clip, device=device)
        human_rms.load_state_dict(ckpt["normalizer"]["human"])
        critic = Critic()
        smat_env.load_weights(critic, ckpt["critic"], "critic", source)
        critic_rms = RunningMeanStd((smat_env.CRITIC_OBS_DIM,), clip=args.obs_clip, device=device)
        critic_rms.load_state_dict(ckpt["normalizer"]["critic"])
    # the banner once the checkpoint has loaded: a wrong checkpoint or flag is the only line printed, and the
    # banner shows the settings inherited from it
    if rank == 0:
        print(f"Stage {STAGE} (human adapts to the exo mass, tau_max 0 N m): pi_h + V_psi learn | "
              f"{num_iterations * batch_size:,} steps = "
              f"{num_iterations} iterations of {args.num_envs} envs x {args.num_steps} steps | backend "
              f"{args.backend}" + (f" ({env_workers} env workers)" if args.backend == "cpu" else "")
              + f", learner on {device} | {world} process(es) | {smat_env.preset_summary(args, Args)}", flush=True)
    if args.resume and not resuming and rank == 0:
        print(f"--resume: no checkpoint at --save {args.save}; starting from --load {args.load}", flush=True)
    human.to(device)
    critic.to(device)
    return_rms = RunningMeanStd((), device=device)  # reward scaling restarts: a new stage (a fork keeps it, below)
    params = list(human.parameters()) + list(critic.parameters())
    optimizer = torch.optim.Adam(params, lr=args.learning_rate, eps=1e-5)
    global_step, start_iteration = 0, 1
    pick = smat_env.new_pick_record(args)  # the recipe's walk checks and the picked step
    if resuming:
        return_rms.load_state_dict(ckpt["normalizer"]["reward"])
        if ckpt["optimizer"] is not None:  # None: a picked copy kept small; it exits at its pick below
            optimizer.load_state_dict(ckpt["optimizer"])
        if ckpt.get("rng") is not None:  # sampling and minibatch order continue where they were
            torch.set_rng_state(ckpt["rng"]["torch"])
            if ckpt["rng"].get("cuda") is not None and device.type == "cuda":
                torch.cuda.set_rng_state(ckpt["rng"]["cuda"], device)
        args.run_name = args.run_name or ckpt["args"].get("run_name")
        args.load = ckpt["args"].get("load", args.load)  # the resumed run's own --load, not this invocation's
        global_step = int(ckpt["global_step"])
        start_iteration = global_step // batch_size + 1
        pick = ckpt.get("pick") or pick
        smat_env.exit_if_picked(pick, args.save, rank)  # the recipe's rule has picked this run's output already
        if rank == 0:
            print(f"resuming {args.save} at global step {global_step} (iteration {start_iteration})")
    elif forked_at is not None:  # a fork: pi_h, V_psi and the reward scaling (V's scale) go on as trained
        return_rms.load_state_dict(ckpt["normalizer"]["reward"])
        if rank == 0:
            print(f"loaded {args.load}: a Stage 2 checkpoint at {forked_at:,} steps; a new Stage 2 run from its "
                  f"pi_h, V_psi and reward scaling (a fresh optimizer; steps counted from 0)")
    else:
        revived = revive_constant_critic_inputs(critic, critic_rms)
        if rank == 0:
            print(f"loaded {args.load}: exo attached, tau_max 0 N m, {revived} critic inputs revived")
    env_overrides = dict(weights=args.weights, max_episode_steps=args.max_episode_steps,
                         reference_path=args.reference, **args.env)
    envs = smat_env.make_vec_env(STAGE, local_envs, seed=args.seed + 1000 * rank, num_workers=env_workers,
                                 backend=args.backend, device=device, **env_overrides)
    if envs.single_observation_space["human"].shape[0] != human_dim:
        raise RuntimeError("the environment's human observation does not match pi_h's input")
    action_dim = envs.single_action_space.shape[0]
    broadcast_parameters([human, critic], world)

    args.run_name = args.run_name or f"{args.exp_name}__{args.seed}__{int(time.time())}"
    logger = smat_env.RunLogger(os.path.join(args.run_dir, args.run_name), vars(args), num_iterations,
                                start_iteration, continue_at_step=global_step if resuming else None,
                                draw_curve=args.learning_curve
                                ) if rank == 0 else None

    def save_checkpoint(path: str) -> None:
        smat_env.save_checkpoint(path, {
            "version": smat_env.CHECKPOINT_VERSION, "stage": STAGE,
            "human": human.state_dict(), "exo": None, "critic": critic.state_dict(),
            "normalizer": {"human": human_rms.state_dict(), "human_exo_torque": None, "exo": None,
                           "critic": critic_rms.state_dict(), "reward": return_rms.state_dict()},
            "args": dataclasses.asdict(args), "global_step": global_step, "optimizer": optimizer.state_dict(),
            "loaded_from": loaded_from, "pick": pick,
            "rng": {"torch": torch.get_rng_state(),
                    "cuda": torch.cuda.get_rng_state(device) if device.type == "cuda" else None},
        })
        stop.resume_hint = f"{path} holds {global_step:,} steps; continue with --resume"

    def to_torch(x) -> torch.Tensor:
        """An env output (NumPy from the CPU backend, already a tensor from Warp) on the learner's device."""
        return torch.as_tensor(x, device=device)

    # rollout storage on the learner's device (normalised observations, as the networks saw them)
    T, N = args.num_steps, local_envs
    obs_human = torch.zeros((T, N, human_dim), device=device)
    obs_critic = torch.zeros((T, N, smat_env.CRITIC_OBS_DIM), device=device)
    actions = torch.zeros((T, N, smat_env.N_MUSCLES), device=device)
    logprobs = torch.zeros((T, N), device=device)
    rewards = torch.zeros((T, N), device=device)
    terminateds = torch.zeros((T, N), device=device)
    truncateds = torch.zeros((T, N), device=device)
    values = torch.zeros((T, N), device=device)
    final_values = torch.zeros((T, N), device=device)
    raw_human = torch.zeros((T, N, human_dim), device=device)
    raw_critic = torch.zeros((T, N, smat_env.CRITIC_OBS_DIM), device=device)
    discounted_return = torch.zeros(N, dtype=torch.float64, device=device)
    raw_returns = torch.zeros((T, N), dtype=torch.float64, device=device)

    saved_step = global_step  # the step count of the checkpoint on disk
    next_obs, _ = envs.reset(seed=args.seed + 1000 * rank + global_step)  # a resumed run: new start states
    next_obs = {k: to_torch(v) for k, v in next_obs.items()}
    start_time = time.time()
    steps_this_run = 0
    # Algorithm 1 lines 10-12: for t = 1 .. T_2, roll out with pi_h and update (pi_h, V_psi) with PPO
    for iteration in range(start_iteration, num_iterations + 1):
        if args.anneal_lr:
            optimizer.param_groups[0]["lr"] = (1.0 - (iteration - 1.0) / num_iterations) * args.learning_rate
        torch.set_num_threads(1)  # small inference batches; idle OpenMP threads would steal the env workers' CPU
        episode_log = smat_env.EpisodeLog()
        reward_scale = 1.0 / torch.sqrt(return_rms.var + return_rms.epsilon).float()
        final_values.zero_()
        t_rollout = time.time()
        # Algorithm 1 line 11 (first half): roll out with pi_h (the exo commands stay 0: pi_e does not exist yet)
        for step in range(args.num_steps):
            if stop.requested and world == 1:  # alone: stop now; under torchrun all stop together, below
                break
            raw_human[step], raw_critic[step] = next_obs["human"], next_obs["critic"]
            obs_human[step] = human_rms.normalize(next_obs["human"])
            obs_critic[step] = critic_rms.normalize(next_obs["critic"])
            with torch.no_grad():
                pi = human.dist(obs_human[step])
                action = pi.sample()
                logprobs[step] = pi.log_prob(action).sum(-1)
                values[step] = critic(obs_critic[step])
            actions[step] = action
            env_action = torch.zeros((N, action_dim), device=device)
            env_action[:, :smat_env.N_MUSCLES] = smat_env.muscle_excitation(action, args.human_excitation)
            next_obs, reward, terminated, truncated, infos = envs.step(env_action)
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

        # update the running statistics with this rollout (used from the next iteration on)
        human_rms.update(raw_human)
        critic_rms.update(raw_critic)
        return_rms.update(raw_returns)

        # flatten the batch
        b_obs_human = obs_human.reshape(-1, human_dim)
        b_obs_critic = obs_critic.reshape(-1, smat_env.CRITIC_OBS_DIM)
        b_actions = actions.reshape(-1, smat_env.N_MUSCLES)
        b_logprobs, b_advantages = logprobs.reshape(-1), advantages.reshape(-1)
        b_returns, b_values = returns.reshape(-1), values.reshape(-1)

        # Algorithm 1 line 11 (second half): PPO update of (pi_h, V_psi)
        torch.set_num_threads(update_threads)
        t_update = time.time()
        local_batch = b_logprobs.shape[0]
        clipfracs, approx_kl, old_approx_kl = [], torch.zeros(()), torch.zeros(())
        epochs_done = 0
        for epoch in range(args.update_epochs):
            b_inds = torch.randperm(local_batch, device=device)
            for start in range(0, local_batch, local_minibatch):
                mb = b_inds[start:start + local_minibatch]
                pi = human.dist(b_obs_human[mb])
                newlogprob = pi.log_prob(b_actions[mb]).sum(-1)
                entropy = pi.entropy().sum(-1)
                newvalue = critic(b_obs_critic[mb])
                logratio = newlogprob - b_logprobs[mb]
                ratio = logratio.exp()
                with torch.no_grad():
                    old_approx_kl = global_mean((-logratio).mean(), world)
                    approx_kl = global_mean(((ratio - 1) - logratio).mean(), world)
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
                if args.human_effort_coef:  # not in the paper (see Args): effort on the mean excitations
                    loss = loss + args.human_effort_coef * smat_env.muscle_excitation(
                        pi.mean, args.human_excitation).mean()
                optimizer.zero_grad()
                loss.backward()
                average_gradients(params, world)
                nn.utils.clip_grad_norm_(params, args.max_grad_norm)
                optimizer.step()
                if args.human_log_std_min is not None or args.human_log_std_max is not None:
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
                "losses/approx_kl": approx_kl.item(), "losses/clipfrac": torch.stack(clipfracs).mean().item(),
                "losses/explained_variance": explained_var, "losses/epochs": epochs_done,
            }
            stats.update(episode_log.pop_statistics())
            logger.log(global_step, iteration, stats)
        # the recipe (not in the paper): a walk check; the first that meets every walking line picks this step
        picked = False
        # (also when a stop was asked during this iteration: the saved step must carry its check, or a resumed run
        # would move the phase or the pick by a check period)
        if args.walk_check_every and iteration % args.walk_check_every == 0:  # recorded in pick, walk_checks.json
            picked = smat_env.walk_check(human, human_rms, args, STAGE, env_overrides, pick, global_step,
                                         device) == "pick"
        # Algorithm 1 line 13: save pi_h^(2) (every --save-every iterations, at the end, and when stopped)
        stopping = (stop.requested and world == 1) or picked  # under torchrun: at the next rollout's end
        if rank == 0 and (iteration % args.save_every == 0 or iteration == num_iterations or stopping):
            save_checkpoint(args.save)
            saved_step = global_step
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
        print(f"saved {args.save} (stage {STAGE}, {global_step} steps)" + smat_env.pick_summary(args, pick))
    if world > 1:  # data parallelism must leave every process with the same parameters
        flat = torch.cat([p.detach().flatten().cpu() for p in params]).numpy().tobytes()
        print(f"rank {rank}: parameter digest {hashlib.sha256(flat).hexdigest()[:16]}", flush=True)
        dist.destroy_process_group()
