"""Benchmark of deploy_exo.py's 50 Hz loop on python-can's virtual bus (simulated X8-25 motors).

    python bench/bench_deploy.py                           # 10 s, the policy controller, random weights
    python bench/bench_deploy.py --policy exo_policy.npz   # your exported policy
    python bench/bench_deploy.py --controller dofc --duration-s 30 --realtime-priority 50

Prints, for the dry-run loop (the same code as on the device, logging to a temporary CSV; the operator's state
and status lines are made as on the device but not shown, so they cost what they cost there):
  * period error |t_k - t_{k-1} - 20 ms| (mean, p99) and overruns;
  * compute time per tick (controller + safety pipeline; mean, p99) and the whole tick's busy time
    (CAN polls and replies with the simulated motors, checks, control, log row);
  * the same period error for a bare time.sleep loop on absolute deadlines run just before, so the
    operating system's own timer jitter on this machine is visible next to the loop's;
  * the controller + pipeline alone, called 10,000 times without the bus.
Targets (issue 4): p99 period error < 2 ms, compute < 1 ms per tick. The weights of the policy do not change
its cost, so without --policy a random-weight network of the trained shape is timed.
"""

from __future__ import annotations

import io
import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import tyro

import sys

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the project's modules, one folder up

import deploy_exo as d  # noqa: E402
from exo_device.contract import EXO_OBS_DIM, ExoPolicy  # noqa: E402

TARGET_PERIOD_P99_MS = 2.0
TARGET_COMPUTE_MS = 1.0


@dataclass
class BenchArgs:
    duration_s: float = 10.0
    """Seconds of armed running (after a 0.5 s standing zero); the bare-sleep baseline runs as long."""
    controller: Literal["policy", "dofc", "zero"] = "policy"
    """Controller to time."""
    policy: Optional[Path] = None
    """Exported exo policy (.npz); none = random weights of the trained shape (timing does not depend on them)."""
    realtime_priority: int = 0
    """SCHED_FIFO priority for the loop (needs root or CAP_SYS_NICE); 0 = normal scheduling."""
    limit_nm: float = 10.0
    """Per-hip torque limit of the run, in N·m."""
    stale_ticks: int = d.default("--stale-ticks")
    """deploy_exo's --stale-ticks for the run; on a VM whose host stalls the guest for 60+ ms use 10, or the
    stale-reply check ends the benchmark (as it should on the device)"""


def random_policy(seed: int = 0) -> ExoPolicy:
    rng = np.random.default_rng(seed)
    shapes = [(128, EXO_OBS_DIM), (64, 128), (2, 64)]
    weights = [(rng.normal(0, 1 / math.sqrt(i), (o, i)), np.zeros(o)) for o, i in shapes]
    return ExoPolicy(weights, np.zeros(EXO_OBS_DIM), np.ones(EXO_OBS_DIM))


def bare_sleep_loop(seconds: float) -> tuple[float, float, float]:
    """Period error (mean, p50, p99 ms) of RealTimeLoop with an empty tick: the machine's own timing floor."""
    rt = d.RealTimeLoop(d.CONTROL_DT_S)
    n = round(seconds / d.CONTROL_DT_S)
    rt.run(lambda period: rt.ticks < n)
    err = rt.period_error_ms()
    return float(err.mean()), float(np.percentile(err, 50)), float(np.percentile(err, 99))


def compute_alone(controller, shaper: d.TorqueShaper, calls: int = 10_000) -> tuple[float, float]:
    """Controller + safety pipeline without the bus (mean, p99 in ms)."""
    rng = np.random.default_rng(1)
    hips = rng.normal(0, 0.3, (calls, 4))
    controller.reset(hips[0])
    times = np.empty(calls)
    for k in range(calls):
        t = time.perf_counter()
        shaper.shape(controller(hips[k]), 1.0)
        times[k] = time.perf_counter() - t
    return float(times.mean() * 1e3), float(np.percentile(times, 99) * 1e3)


def verdict(value: float, target: float) -> str:
    return "meets" if value < target else "MISSES"


def main(bench: BenchArgs) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        policy_path = bench.policy
        if bench.controller == "policy" and policy_path is None:
            policy_path = Path(tmp) / "random_exo_policy.npz"
            random_policy().save(policy_path)
        args = d.Args(limit_nm=bench.limit_nm, controller=bench.controller, policy=policy_path or Path("unused.npz"),
                      dry_run=True, yes=True, duration_s=bench.duration_s, zero_s=0.5, log=Path(tmp) / "bench.csv",
                      realtime_priority=bench.realtime_priority, stale_ticks=bench.stale_ticks)
        try:
            d.validate(args)
        except d.ConfigError as exc:
            print(f"bench_deploy: {exc}")
            return 2

        base_mean, base_p50, base_p99 = bare_sleep_loop(bench.duration_s)
        result = d.run_session(args, install_signals=False, out=io.StringIO())
        if result.exit_code != 0:
            print(f"bench_deploy: the dry run did not finish cleanly: {result.message}")
            return result.exit_code
        s = result.summary
        ctrl = d.build_controller(args)
        shaper = d.TorqueShaper(bench.limit_nm, args.kt_nm_per_a, args.rate_limit_nm_per_s)
        alone_mean, alone_p99 = compute_alone(ctrl, shaper)

    what = "random-weight policy" if bench.controller == "policy" and bench.policy is None else bench.controller
    print(f"deploy_exo dry run on the virtual bus: {what}, {bench.duration_s:g} s armed, {s['ticks']} ticks, "
          f"SCHED_FIFO {bench.realtime_priority or 'off'}")
    print(f"  period error     mean {s['period_error_mean_ms']:.3f} ms   p50 {s['period_error_p50_ms']:.3f} ms   "
          f"p99 {s['period_error_p99_ms']:.3f} ms   "
          f"(target p99 < {TARGET_PERIOD_P99_MS:g} ms: {verdict(s['period_error_p99_ms'], TARGET_PERIOD_P99_MS)})")
    print(f"  overruns         {s['overruns']}")
    print(f"  compute per tick mean {s['compute_mean_ms']:.3f} ms   p99 {s['compute_p99_ms']:.3f} ms   "
          f"(target < {TARGET_COMPUTE_MS:g} ms: {verdict(s['compute_p99_ms'], TARGET_COMPUTE_MS)})")
    print(f"  whole tick busy  mean {s['tick_busy_mean_ms']:.3f} ms   p99 {s['tick_busy_p99_ms']:.3f} ms   "
          "(CAN polls + replies, checks, control, log row)")
    print(f"bare time.sleep loop on this machine, same length: period error mean {base_mean:.3f} ms   "
          f"p50 {base_p50:.3f} ms   p99 {base_p99:.3f} ms")
    print(f"controller + safety pipeline alone, 10,000 calls: mean {alone_mean * 1e3:.1f} us   "
          f"p99 {alone_p99 * 1e3:.1f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(tyro.cli(BenchArgs)))
