"""Training benchmark (not a test): end-to-end PPO throughput and a Stage 1 learning check.

    python bench_train.py throughput      # ~4 min on 2 cores
    python bench_train.py learning        # ~12 min on 2 cores (8 PPO iterations = 524,288 steps)

throughput: stage1_gait.py at the paper's settings (32 envs x 2048 steps, 4 minibatches of 16384, 20
  epochs) for ``--iterations`` PPO iterations, its SPS (from its progress.csv) against the environment-
  only throughput of the same 32-env vector env stepped with the initial policy's action distribution,
  measured before and after in the same run (their mean is the reference). Target ratio >= 0.75.
learning: stage1_gait.py for a fixed budget, then the trained deterministic policy against a random policy
  (uniform excitations in [0, 1]) in the Stage 1 env, same seeds: mean episode length (s) and the mean
  per-episode imitation return (sum of r_qpos + r_qvel, unweighted, as defined in Table I).
"""

import csv
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Union

import numpy as np
import tyro

import smat_env

ROOT = Path(__file__).resolve().parent


@dataclass
class Throughput:
    iterations: int = 2
    """PPO iterations of stage1_gait.py to time (65,536 steps each)"""
    env_steps: int = 512
    """vector-env steps (x 32 envs) per environment-only measurement"""
    seed: int = 1
    """seed of the training run and of the env-only rollouts"""


@dataclass
class Learning:
    iterations: int = 8
    """PPO iterations of stage1_gait.py (65,536 steps each at the paper's settings)"""
    episodes: int = 20
    """evaluation episodes per policy (seeds 0 .. episodes-1)"""
    seed: int = 1
    """seed of the training run"""
    save: str = "bench_stage1.pt"
    """where the trained checkpoint is written (kept for inspection)"""


def train_stage1(total_steps: int, seed: int, save: str, run_dir: str) -> list[dict[str, str]]:
    cmd = [sys.executable, str(ROOT / "stage1_gait.py"), "--total-timesteps", str(total_steps), "--seed", str(seed),
           "--save", save, "--run-dir", run_dir]
    print("$ python", Path(cmd[1]).name, " ".join(cmd[2:]), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)
    progress = next(Path(run_dir).glob("*/progress.csv"))
    with open(progress) as f:
        return list(csv.DictReader(f))


def env_only_sps(steps: int, seed: int) -> float:
    envs = smat_env.make_vec_env(1, 32, seed=seed)
    rng = np.random.default_rng(seed)
    envs.reset(seed=seed)
    std = np.exp(-1.0)  # stage1_gait.py's initial human_log_std_init
    actions = rng.normal(0.0, std, (steps, 32, smat_env.N_MUSCLES))
    t0 = time.perf_counter()
    for a in actions:
        envs.step(a)
    sps = steps * 32 / (time.perf_counter() - t0)
    envs.close()
    return sps


def run_throughput(args: Throughput) -> None:
    before = env_only_sps(args.env_steps, args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        rows = train_stage1(args.iterations * 65536, args.seed, os.path.join(tmp, "s1.pt"), os.path.join(tmp, "runs"))
    after = env_only_sps(args.env_steps, args.seed + 1)
    train_sps = float(rows[-1]["charts/SPS"])
    rollout = np.mean([float(r["charts/rollout_seconds"]) for r in rows])
    update = np.mean([float(r["charts/update_seconds"]) for r in rows])
    env_ref = 0.5 * (before + after)
    print(f"environment only (32 envs): {before:.0f} and {after:.0f} steps/s (mean {env_ref:.0f})")
    print(f"training (stage1_gait.py, paper settings, {args.iterations} iterations): {train_sps:.0f} steps/s; "
          f"per iteration rollout {rollout:.1f} s, PPO update {update:.1f} s")
    print(f"ratio training / environment-only: {train_sps / env_ref:.2f} (target >= 0.75)")


def evaluate_policy(policy, episodes: int) -> tuple[float, float, float]:
    """Mean episode length (s), mean per-episode imitation return (r_qpos + r_qvel) and its SD."""
    env = smat_env.make_env(1)
    lengths, imitation = [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=ep)
        n, total = 0, 0.0
        while True:
            obs, _, term, trunc, info = env.step(policy(obs))
            n += 1
            total += info["reward_terms"]["r_qpos"] + info["reward_terms"]["r_qvel"]
            if term or trunc:
                break
        lengths.append(n * smat_env.CONTROL_DT_S)
        imitation.append(total)
    return float(np.mean(lengths)), float(np.mean(imitation)), float(np.std(imitation))


def untrained_policy(seed: int):
    """The deterministic action of stage1_gait.py's freshly initialised pi_h (normaliser at its prior)."""
    import torch

    import stage1_gait

    torch.manual_seed(seed)
    human = stage1_gait.HumanActor(smat_env.HUMAN_OBS_DIM)
    rms = stage1_gait.RunningMeanStd((smat_env.HUMAN_OBS_DIM,))

    def act(obs):
        with torch.no_grad():
            return human.mean_net(rms.normalize(torch.as_tensor(obs["human"]))).clamp(0, 1).numpy().astype(float)
    return act


def run_learning(args: Learning) -> None:
    import evaluate

    steps = args.iterations * 65536
    with tempfile.TemporaryDirectory() as tmp:
        rows = train_stage1(steps, args.seed, args.save, os.path.join(tmp, "runs"))
    trained = evaluate.CheckpointPolicy(Path(args.save))
    rng = np.random.default_rng(0)
    random_policy = lambda obs: rng.uniform(0.0, 1.0, smat_env.N_MUSCLES)  # noqa: E731
    t_len, t_imit, t_sd = evaluate_policy(trained, args.episodes)
    r_len, r_imit, r_sd = evaluate_policy(random_policy, args.episodes)
    i_len, i_imit, i_sd = evaluate_policy(untrained_policy(args.seed), args.episodes)
    first, last = rows[0], rows[-1]
    print(f"budget: {steps:,} steps of stage1_gait.py at the paper's settings ({args.iterations} PPO iterations) "
          f"on {len(os.sched_getaffinity(0))} cores")
    print(f"training episodes (stochastic policy): length {float(first['charts/episodic_length']) * 0.02:.2f} s "
          f"in iteration 1 -> {float(last['charts/episodic_length']) * 0.02:.2f} s in iteration {last['iteration']}")
    print(f"{args.episodes} evaluation episodes, same seeds | mean episode length | imitation return "
          f"(r_qpos + r_qvel per episode)")
    print(f"  trained (deterministic)  {t_len:6.2f} s | {t_imit:.3f} ± {t_sd:.3f}")
    print(f"  random (uniform [0, 1])  {r_len:6.2f} s | {r_imit:.3f} ± {r_sd:.3f}")
    print(f"  untrained pi_h (its mean) {i_len:5.2f} s | {i_imit:.3f} ± {i_sd:.3f}")


if __name__ == "__main__":
    job: Union[Throughput, Learning] = tyro.extras.subcommand_cli_from_dict(
        {"throughput": Throughput, "learning": Learning})
    run_throughput(job) if isinstance(job, Throughput) else run_learning(job)
