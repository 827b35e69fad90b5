"""Environment throughput benchmark (not a test): prints ratios measured in one run on the same model.

    python bench/bench_env.py                  # about 1-2 minutes on 2 cores

1. Single ``SmatEnv`` steps/s against a bare ``mj_step(nstep=10)`` loop replaying exactly the same
   trajectories (same start states, same controls, resets where the env reset): target ratio >= 0.85.
2. The 32-env ``SmatVecEnv`` (worker processes, one per core) against the single env: target >= 1.7x on
   2 cores.
3. For the record of the design choice: physics-only throughput of ``mujoco.rollout`` with 1 and 2
   threads on 32 states (batched native stepping; the obs/reward Python work would still run serially).
4. The physics switches of ``--preset fast`` side by side: ``SmatEnv`` steps/s with the model's
   leg-against-leg contacts (``leg_self_collision`` 1, the default) and without (0), same actions and seeds.

Each comparison alternates its two sides ``--repeats`` times and reports the median ratio.

    python bench/bench_env.py --backend warp --num-envs 1024 4096 8192      # on a GPU (device cuda)

The MuJoCo Warp backend (smat.warp_backend.WarpVecEnv): control steps/s per number of worlds (random actions
drawn on the device, resets included), the share of a step spent outside the 10 physics substeps
(observations, rewards, resets and the extra forward), and the ratio to the 32-env CPU vector env measured
in the same run. On a GPU it also profiles one physics substep at the largest size (MuJoCo Warp's event
tracer: collision, constraint, solver, ...) and reports the solver's iterations per world.
``--device cpu`` runs the same on Warp's CPU device (tests only; use a few worlds).
"""

from dataclasses import dataclass
import statistics
import time
from typing import Literal, Optional

import mujoco
import mujoco.rollout
import numpy as np
import tyro

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the project's modules, one folder up

import smat_env  # noqa: E402


@dataclass
class Args:
    stage: int = 2
    """Paper stage whose model is measured (2 = human + attached exo)."""
    steps: int = 2000
    """Control steps per single-env measurement."""
    vec_steps: int = 100
    """Vector-env steps per measurement (x num_envs control steps)."""
    num_envs: Optional[tuple[int, ...]] = None
    """Sub-envs of the vector env: one number for the CPU backend (default the paper's 32), one or more
    for the Warp backend (default 1024 4096 8192)."""
    backend: Literal["cpu", "warp"] = "cpu"
    """cpu: SmatEnv and SmatVecEnv ([1]-[3]); warp: the MuJoCo Warp vector env."""
    device: Optional[str] = None
    """Warp backend: cuda, cuda:N or cpu (default cuda when available)."""
    warp_steps: int = 200
    """Warp backend: timed control steps per size (after 10 warm-up steps)."""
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


def cpu_vec_sps(stage: int, num_envs: int, steps: int, seed: int) -> tuple[float, int]:
    """Control steps/s of the CPU vector env (worker processes) with random excitations."""
    vec = smat_env.make_vec_env(stage, num_envs, seed=seed)
    rng = np.random.default_rng(seed)
    actions = random_actions(smat_env.make_env(stage), steps * num_envs, rng)
    vec.reset(seed=seed)
    t0 = time.perf_counter()
    for a in actions.reshape(steps, num_envs, -1):
        vec.step(a)
    sps = steps * num_envs / (time.perf_counter() - t0)
    workers = vec.num_workers
    vec.close()
    return sps, workers


def _flat_trace(trace: dict, depth: int = 0, prefix: str = "") -> list[tuple[str, float]]:
    """MuJoCo Warp's EventTracer tree -> [(name, ms summed over calls)], two levels deep."""
    out = []
    for name, (events, sub) in trace.items():
        out.append((prefix + name, float(sum(events))))
        if depth < 1:
            out += _flat_trace(sub, depth + 1, prefix + "  ")
    return out


def profile_substep(env, substeps: int = 10) -> None:
    """One physics substep at this size, timed per MuJoCo Warp function (eager launches, not the graph)."""
    import warp as wp
    from mujoco_warp._src import warp_util

    with wp.ScopedDevice(env.device):
        with warp_util.EventTracer() as tracer:
            for _ in range(substeps):
                env._mjw.step(env._m, env._d)
            wp.synchronize_device(env.device)
            rows = _flat_trace(tracer.trace())
    niter = env._d.solver_niter.numpy()
    nefc = env._d.nefc.numpy()
    print(f"    profile of one substep at {env.num_envs} worlds (ms, mean of {substeps}, eager launches):")
    for name, ms in rows:
        print(f"      {name:<34s} {ms / substeps:8.3f}")
    print(f"    solver iterations per world: mean {niter.mean():.1f}, max {niter.max()} (opt.iterations "
          f"{env._m.opt.iterations}); constraint rows per world: mean {nefc.mean():.0f}, max {nefc.max()} "
          f"(njmax {env.njmax})")


def main_warp(args: Args) -> None:
    import torch

    import smat.warp_backend

    sizes = args.num_envs or (1024, 4096, 8192)
    device = smat.warp_backend.resolve_device(args.device)
    cuda = device.startswith("cuda")
    sync = (lambda: torch.cuda.synchronize(device)) if cuda else (lambda: None)
    print(f"Warp backend, stage {args.stage}, device {device}"
          + (f" ({torch.cuda.get_device_name(device)})" if cuda else "")
          + f"; {args.warp_steps} timed control steps x {smat_env.FRAME_SKIP} substeps per size", flush=True)
    cpu_sps, workers = cpu_vec_sps(args.stage, 32, args.vec_steps, args.seed)
    print(f"    reference: CPU SmatVecEnv(32 envs, {workers} workers) {cpu_sps:8.0f} control steps/s", flush=True)
    for n in sizes:
        t0 = time.perf_counter()
        env = smat_env.make_vec_env(args.stage, n, seed=args.seed, backend="warp", device=device)
        build_s = time.perf_counter() - t0
        env.reset(seed=args.seed)
        gen = torch.Generator(device=device).manual_seed(args.seed)
        low = torch.as_tensor(env.single_action_space.low, device=device)
        high = torch.as_tensor(env.single_action_space.high, device=device)
        high = torch.where(low < 0, high, 0.3 * high)  # excitations in [0, 0.3] as above, exo u in [-1, 1]

        def run(steps: int) -> float:
            sync()
            t = time.perf_counter()
            for _ in range(steps):
                env.step(low + (high - low) * torch.rand(n, env.adim, generator=gen, device=device))
            sync()
            return time.perf_counter() - t

        run(10)
        t_env = run(args.warp_steps)
        sync()
        t = time.perf_counter()
        for _ in range(args.warp_steps):
            env._launch("physics")
        sync()
        t_phys = time.perf_counter() - t
        env.check_faults()
        sps = n * args.warp_steps / t_env
        print(f"{n:7d} worlds: {sps:9.0f} control steps/s = {sps * smat_env.FRAME_SKIP:10.0f} physics steps/s | "
              f"physics alone {n * args.warp_steps / t_phys:9.0f} control steps/s | outside physics "
              f"{max(0.0, 1 - t_phys / t_env):4.0%} of a step | {sps / cpu_sps:6.3g}x the CPU vector env | "
              f"built in {build_s:.1f} s" + (f", CUDA graphs {'on' if env.cuda_graph else 'OFF'}" if cuda else ""),
              flush=True)
        if cuda and n == max(sizes):
            try:
                profile_substep(env)
            except Exception as exc:  # the profile is extra information; never lose the numbers above
                print(f"    (profile failed: {type(exc).__name__}: {exc})")
        env.close()
    print("(the first size's build time includes compiling or loading Warp's kernels)")
    print("goal on one H100: >= 100,000 control steps/s at 8192 worlds; below 50,000 at 4096, see the profile")


def main(args: Args) -> None:
    if args.backend == "warp":
        main_warp(args)
        return
    if args.num_envs is not None and len(args.num_envs) != 1:
        raise SystemExit("error: the CPU backend takes one --num-envs (the vector env's size)")
    args.num_envs = args.num_envs[0] if args.num_envs else 32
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

    # [4] the physics switch of --preset fast: no leg-against-leg contacts
    envs = {legs: smat_env.make_env(args.stage, leg_self_collision=legs) for legs in (1, 0)}
    sps = {legs: [] for legs in envs}
    for r in range(args.repeats):
        for legs, e in envs.items():
            t, _ = run_env(e, actions, args.seed + r)
            sps[legs].append(args.steps / t)
    ratio = statistics.median([b / a for a, b in zip(sps[1], sps[0])])
    print(f"[4] SmatEnv with leg-against-leg contacts {statistics.median(sps[1]):8.0f} steps/s | without "
          f"(leg_self_collision 0) {statistics.median(sps[0]):8.0f} steps/s | ratio {ratio:.2f}x")


if __name__ == "__main__":
    main(tyro.cli(Args))
