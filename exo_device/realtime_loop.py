"""Soft real-time scheduling for the device loop (``deploy_exo.py``): ticks on absolute deadlines, SCHED_FIFO for
the loop's thread, and a garbage collector kept out of the loop's way. Device-side: the standard library, numpy and
``exo_device.x8_motors.SetupError`` only (a scheduling request the OS refuses is a set-up error, like a motor that
does not answer). Kept apart from the loop itself as the Open Source Leg SDK keeps its SoftRealtimeLoop apart."""

from __future__ import annotations

import contextlib
import gc
import math
import os
import time
from typing import Callable

import numpy as np

from exo_device.contract import CONTROL_DT_S
from exo_device.x8_motors import SetupError


class RealTimeLoop:
    """Calls ``tick(period_s)`` at t0 + k*dt; a late tick counts an overrun and skips missed slots (no burst)."""

    def __init__(self, dt_s: float = CONTROL_DT_S, clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.dt_s, self.clock, self.sleep = dt_s, clock, sleep
        self.periods_s: list[float] = []
        self.overruns = 0
        self.ticks = 0

    def run(self, tick: Callable[[float], bool]) -> None:
        t0 = self.clock()
        k, last_start = 0, None
        while True:
            deadline = t0 + k * self.dt_s
            now = self.clock()
            if now < deadline:
                self.sleep(deadline - now)
                now = self.clock()
            period = math.nan if last_start is None else now - last_start
            if last_start is not None:
                self.periods_s.append(period)
            last_start = now
            self.ticks += 1
            if not tick(period):
                return
            k += 1
            end = self.clock()
            if end > t0 + k * self.dt_s:
                self.overruns += 1
                k = math.floor((end - t0) / self.dt_s) + 1

    def period_error_ms(self) -> np.ndarray:
        return np.abs(np.array(self.periods_s) - self.dt_s) * 1e3


@contextlib.contextmanager
def realtime_priority(priority: int):
    """SCHED_FIFO for the calling thread (the loop) while inside; 0 leaves the scheduling alone."""
    if priority == 0:
        yield
        return
    try:
        old = (os.sched_getscheduler(0), os.sched_getparam(0))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        raise SetupError(f"cannot run the loop at SCHED_FIFO priority {priority}: {exc} "
                         "(run as root or grant CAP_SYS_NICE, or leave --realtime-priority at 0)") from None
    try:
        yield
    finally:
        os.sched_setscheduler(0, *old)


@contextlib.contextmanager
def quiet_garbage_collector():
    """Move what set-up allocated out of the collector's view, so its passes stay short during the loop."""
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()
