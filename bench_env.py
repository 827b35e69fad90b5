"""Environment throughput benchmark (not a test): prints ratios measured in one run on the same model.

    python bench_env.py                  # about 1-2 minutes on 2 cores

1. Single ``SmatEnv`` steps/s against a bare ``mj_step(nstep=10)`` loop replaying exactly the same
   trajectories (same start states, same controls, resets where the env reset): target ratio >= 0.85.
2. The 32-env ``SmatVecEnv`` (worker processes, one per core) against the single env: target >= 1.7x on
   2 cores.
3. For the record of the design choice: physics-only throughput of ``mujoco.rollout`` with 1 and 2
   threads on 32 states (batched native stepping; the obs/reward Python work would still run serially).

Each comparison alternates its two sides ``--repeats`` times and reports the median ratio.
"""

from dataclasses import dataclass
import statistics
import time

import mujoco
import mujoco.rollout
import numpy as np
import tyro

import smat_env


@dataclass
class Args:
    stage: int = 2
    """Paper stage whose model is measured (2 = human + attached exo)."""
    steps: int = 2000
    """Control steps per single-env measurement."""
    vec_steps: int = 100
    """Vector-env steps per measurement (x num_envs control steps)."""
    num_envs: int = 32
    """Sub-envs of the vector env (the paper's 32)."""
    repeats: int = 5
    """Alternations of each A/B comparison."""
    seed: int = 0
    """Seed of the random excitations and of the resets."""


def random_actions(env, n, rng):
    a = rng.uniform(0.0, 0.3, (n, env.action_space.shape[0]))
    if env.n_exo:
        a[:, smat_env.N_MUSCLES:] = rng.uniform(-1, 1, (n, 2))
    return a


def run_env(env, actions, seed):
    """Step the env through ``actions``; return (seconds, episodes) where an episode is (start state, length)."""
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(env.model, spec))
    env.reset(seed=seed)
    episodes, length = [], 0
    mujoco.mj_getState(env.model, env.data, state, spec)
    start = state.copy()
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        length += 1
        if term or trunc:
            episodes.append((start, length))
            env.reset()
            mujoco.mj_getState(env.model, env.data, state, spec)
            start, length = state.copy(), 0
    elapsed = time.perf_counter() - t0
    episodes.append((start, length))
    return elapsed, episodes


def run_bare(model, episodes, ctrls):
    """Replay the env's trajectories with a bare mj_step loop (same substeps, same controls)."""
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    data = mujoco.MjData(model)
    k = 0
    t0 = time.perf_counter()
    for start, length in episodes:
        mujoco.mj_setState(model, data, start, spec)
        for _ in range(length):
            data.ctrl[:] = ctrls[k]
            mujoco.mj_step(model, data, nstep=smat_env.FRAME_SKIP)
            k += 1
    return time.perf_counter() - t0


def main(args: Args) -> None:
    rng = np.random.default_rng(args.seed)
    env = smat_env.make_env(args.stage)
    actions = random_actions(env, args.steps, rng)
    lo = np.r_[np.zeros(smat_env.N_MUSCLES), -np.ones(env.n_exo)]
    ctrls = np.clip(actions, lo, 1.0)
    print(f"stage {args.stage} model: nq={env.model.nq} nu={env.model.nu}; {args.steps} control steps "
          f"x {smat_env.FRAME_SKIP} substeps")

    ratios, env_sps, bare_sps = [], [], []
    for r in range(args.repeats):
        t_env, episodes = run_env(env, actions, args.seed + r)
        t_bare = run_bare(env.model, episodes, ctrls)
        ratios.append(t_bare / t_env)
        env_sps.append(args.steps / t_env)
        bare_sps.append(args.steps / t_bare)
    n_eps = len(episodes)
    print(f"[1] SmatEnv {statistics.median(env_sps):8.0f} steps/s | bare mj_step loop "
          f"{statistics.median(bare_sps):8.0f} steps/s | ratio {statistics.median(ratios):.3f} "
          f"(target >= 0.85; {n_eps} episodes per run, resets included)")

    vec_ratios, vec_sps, single_sps = [], [], []
    vec = smat_env.make_vec_env(args.stage, args.num_envs, seed=args.seed)
    vec_actions = random_actions(env, args.vec_steps * args.num_envs, rng).reshape(args.vec_steps, args.num_envs, -1)
    for r in range(args.repeats):
        vec.reset(seed=args.seed + r)
        t0 = time.perf_counter()
        for a in vec_actions:
            vec.step(a)
        t_vec = time.perf_counter() - t0
        t_env, _ = run_env(env, actions[: args.steps], args.seed + r)
        vec_sps.append(args.vec_steps * args.num_envs / t_vec)
        single_sps.append(args.steps / t_env)
        vec_ratios.append(vec_sps[-1] / single_sps[-1])
    print(f"[2] SmatVecEnv({args.num_envs} envs, {vec.num_workers} workers) {statistics.median(vec_sps):8.0f} "
          f"steps/s | single SmatEnv {statistics.median(single_sps):8.0f} steps/s | ratio "
          f"{statistics.median(vec_ratios):.2f}x (target >= 1.7x on 2 cores)")
    vec.close()

    # [3] batched native stepping, physics only: 32 states x 10 substeps per call.
    model = env.model
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    states = []
    for k in range(args.num_envs):
        env.reset(seed=args.seed + k)
        s = np.empty(mujoco.mj_stateSize(model, spec))
        mujoco.mj_getState(model, env.data, s, spec)
        states.append(s)
    states = np.array(states)
    ctrl = np.repeat(ctrls[: args.num_envs, None, :], smat_env.FRAME_SKIP, axis=1)
    calls = max(1, args.vec_steps // 2)
    out = {}
    for nthread in (1, 2):
        datas = [mujoco.MjData(model) for _ in range(nthread)]
        with mujoco.rollout.Rollout(nthread=nthread) as ro:
            t0 = time.perf_counter()
            for _ in range(calls):
                ro.rollout(model, datas, states, ctrl)
            out[nthread] = calls * args.num_envs / (time.perf_counter() - t0)
    print(f"[3] mujoco.rollout physics only: 1 thread {out[1]:8.0f} | 2 threads {out[2]:8.0f} control steps/s "
          f"({out[2] / out[1]:.2f}x; obs/reward work would remain serial in Python)")


if __name__ == "__main__":
    main(tyro.cli(Args))
