"""The operator's side of the device program (``deploy_exo.py``): what the operator answers, sees and reads.

* Before the loop, ``confirm_operator``: the arming dialogue at the terminal, on the device and in the dry run
  alike (``--yes`` skips it).
* While it runs, ``StopSignals``: SIGINT (Ctrl-C) or SIGTERM asks the loop to fade out, a second one stops it at
  once; and ``OperatorDisplay``: a line on every change of ``LoopState`` and a status line every second, printed
  by a thread so that a blocked terminal cannot stall the 50 Hz loop.
* After it, ``summarize`` / ``format_summary``: the timing, the faults and which motors acknowledged 0x80.

``LoopState``, the loop's states, is defined here, with the display that shows them, so that this module needs
nothing of ``deploy_exo`` (which imports it; no import loop); ``deploy_exo.DeployLoop`` makes the transitions.
The calibration dialogue (``--calibrate``, ``deploy_exo.run_calibration``) stays with the loop's parts it is built
from. Device-side: numpy only, and of the project ``exo_device.x8_motors``.
"""

from __future__ import annotations

import enum
import math
import queue
import signal
import sys
import threading
from typing import Optional, Sequence

import numpy as np

from exo_device.x8_motors import SIDES, MotorPair, SetupError

# deploy_exo's types (Args, DeployLoop, RealTimeLoop) are named in string annotations only, never imported, not even
# for type checkers: deploy_exo imports this module, so that would be an import loop (hence the noqa: F821 below).


# --------------------------------------------------------------------------------------------------
# The loop's states: what the operator is shown, and the log's state column
# --------------------------------------------------------------------------------------------------
class LoopState(str, enum.Enum):
    ZEROING = "zeroing"  # motors off, wearer standing, angles averaged
    RAMP = "ramp"  # armed, soft-start gain rising 0 -> 1
    ASSIST = "assist"  # full gain
    FADE = "fade"  # stop requested, gain falling to 0
    FAULT = "fault"  # latched: torque zero, motors off, until operator_reset()
    OFF = "off"  # finished, motors off


# --------------------------------------------------------------------------------------------------
# Before the loop: the operator arms it
# --------------------------------------------------------------------------------------------------
def confirm_operator(args: "deploy_exo.Args", out=None) -> bool:  # noqa: F821 (deploy_exo imports us)
    """An operator at the terminal arms the loop: on the device, and in the dry run so it rehearses the same
    dialogue (``--yes`` skips it in both)."""
    if args.yes:
        return True
    out = out or sys.stdout
    if not sys.stdin.isatty():
        raise SetupError("no operator terminal to confirm arming: run from a terminal, or pass --yes")
    if args.dry_run:
        print("Dry run: simulated motors and a scripted wearer; nobody wears the device. The dialogue is the "
              "device's:", file=out)
    print("Before arming: e-stop in reach, device fitted, wearer standing still and upright.\n"
          f"Limit {args.limit_nm:g} N·m per hip, controller {args.controller}.", file=out, flush=True)
    try:
        answer = input("Type 'arm' and Enter to zero the angles and start (anything else aborts): ")
    except EOFError:
        return False
    return answer.strip() == "arm"


# --------------------------------------------------------------------------------------------------
# While the loop runs: the operator's stop (Ctrl-C, SIGTERM) and the terminal
# --------------------------------------------------------------------------------------------------
class StopSignals:
    """SIGINT/SIGTERM ask the loop to fade out; a second signal stops at once. Restores the old handlers."""

    def __init__(self, loop: "deploy_exo.DeployLoop") -> None:  # noqa: F821 (deploy_exo imports us)
        self.loop, self.received = loop, 0

    def _handle(self, signum, frame) -> None:
        self.received += 1
        self.loop.request_stop(signal.Signals(signum).name, immediate=self.received > 1)

    def __enter__(self) -> "StopSignals":
        self._old = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._old.items():
            signal.signal(s, handler)


STATUS_EVERY_S = 1.0  # the status line: at most this often, so a terminal can be read while the wearer walks


def _fmt_pair(values: Sequence[float], fmt: str) -> str:
    """Right and left as ``R/L`` wants them: ``+0.8/-1.6`` (``--`` for a value not known yet)."""
    return "/".join("--" if not math.isfinite(v) else format(v, fmt) for v in values)


class OperatorDisplay:
    """Terminal lines for the operator, on the device and in the dry run alike (the log is unchanged by it):

    * a state line on every transition, ``zeroing`` -> ``standing`` (zero taken) -> ``armed`` (standing pose
      checked) -> ``ramp`` -> ``assist`` -> ``fade`` -> ``off``, or ``FAULT`` with its cause, and a ``ramp``
      line when a stall restarts the soft start;
    * a status line at most every ``status_every_s`` seconds of loop time: commanded and measured torque (hip
      frame, N·m), hip angle (deg), hip speed (deg/s) and the largest period error since the last one (ms).

    Each line starts with the tick's time (s since the loop started, the log's ``t_s``). Inside ``with`` the lines
    go through a queue to a printing thread: a terminal that blocks (a paused pager, a full pipe) must not stall
    the 50 Hz loop. Outside ``with`` they are printed at once (tests, embedding programs)."""

    def __init__(self, out=None, status_every_s: float = STATUS_EVERY_S) -> None:
        self.out = out or sys.stdout
        self.status_every_s = status_every_s
        self._shown_state: Optional[LoopState] = None
        self._last_status_t = 0.0  # the first status line comes a second after the start
        self._period_error_max_ms = math.nan
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: Optional[threading.Thread] = None

    def __enter__(self) -> "OperatorDisplay":
        self._thread = threading.Thread(target=self._run, name="operator-display", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._queue.put(None)
        if self._thread is not None:
            self._thread.join(timeout=2.0)  # a blocked terminal must not hold up the exit
        self._thread = None

    def _run(self) -> None:
        while (line := self._queue.get()) is not None:
            print(line, file=self.out, flush=True)

    def _emit(self, t_s: float, text: str) -> None:
        line = f"{t_s:8.2f} s  {text}"
        if self._thread is None:
            print(line, file=self.out, flush=True)
        else:
            self._queue.put(line)

    def after_tick(self, loop: "deploy_exo.DeployLoop") -> None:  # noqa: F821 (deploy_exo imports us)
        """Called by the loop at the end of every tick."""
        t = loop.t_s
        for name, detail in loop.notes:
            self._emit(t, f"{name}: {detail}")
        if loop.state is not self._shown_state or loop.event:
            self._emit(t, self._state_line(loop))
            self._shown_state = loop.state
        err_ms = abs(loop.period_s - loop.settings.dt_s) * 1e3
        if math.isfinite(err_ms) and not err_ms <= self._period_error_max_ms:  # (a nan maximum: none yet)
            self._period_error_max_ms = err_ms
        if t - self._last_status_t >= self.status_every_s - 1e-9:  # 1e-9: float sums of 20 ms ticks
            self._emit(t, self._status_line(loop))
            self._last_status_t, self._period_error_max_ms = t, math.nan

    def _state_line(self, loop: "deploy_exo.DeployLoop") -> str:  # noqa: F821 (deploy_exo imports us)
        st, s, limit = loop.state, loop.settings, loop.shaper.limit_nm
        if st is LoopState.ZEROING:
            return (f"zeroing: wearer standing still and upright, motors off ({s.zero_ticks * s.dt_s:g} s of "
                    "standing zero)")
        if st is LoopState.RAMP:
            why = loop.event or ("re-armed by the operator" if self._shown_state is LoopState.FAULT else "")
            return (f"ramp: torque soft-starts over {s.ramp_s:g} s, limit {limit:g} N·m per hip"
                    + (f" ({why})" if why else ""))
        if st is LoopState.ASSIST:
            return f"assist: full gain, limit {limit:g} N·m per hip"
        if st is LoopState.FADE:
            return f"fade: stop ({loop.stop_cause}), torque fading out over {s.fade_s:g} s"
        if st is LoopState.OFF:
            return f"off: stopped ({loop.cause or 'done'}), both motors off (0x80)"
        return f"FAULT: {loop.cause} - torque zero, both motors off (0x80)"

    def _status_line(self, loop: "deploy_exo.DeployLoop") -> str:  # noqa: F821 (deploy_exo imports us)
        cal = loop.calibration
        measured = [cal.sign[s] * smp.iq_a * cal.kt_nm_per_a if smp else math.nan
                    for s, smp in enumerate(loop.last_samples)]
        speed = [float(cal.sign[s] * smp.speed_dps) if smp else math.nan for s, smp in enumerate(loop.last_samples)]
        angle = np.degrees(loop.hip[:2])  # nan until the standing zero is taken
        # ~120 columns: each pair is right/left in the hip frame; meas = the motor's current x --kt; the
        # period error is the largest since the last status line
        period = '--' if not math.isfinite(self._period_error_max_ms) else f'{self._period_error_max_ms:.2f}'
        return (f"status {loop.state.value}: R/L torque {_fmt_pair(loop.tau_nm, '+.1f')} N·m meas "
                f"{_fmt_pair(measured, '+.1f')} | hip {_fmt_pair(angle, '+.1f')} deg {_fmt_pair(speed, '+.0f')} "
                f"deg/s | period error {period} ms")


# --------------------------------------------------------------------------------------------------
# After the loop: the summary
# --------------------------------------------------------------------------------------------------
def summarize(loop: "deploy_exo.DeployLoop",  # noqa: F821 (deploy_exo imports us)
              timing: "deploy_exo.RealTimeLoop", motors: MotorPair) -> dict:  # noqa: F821 (deploy_exo imports us)
    err = timing.period_error_ms()
    periods = np.array(timing.periods_s) * 1e3
    compute = np.array(loop.compute_s) * 1e3
    return dict(
        ticks=timing.ticks,
        period_mean_ms=float(periods.mean()) if periods.size else math.nan,
        period_error_mean_ms=float(err.mean()) if err.size else math.nan,
        period_error_p50_ms=float(np.percentile(err, 50)) if err.size else math.nan,
        period_error_p99_ms=float(np.percentile(err, 99)) if err.size else math.nan,
        overruns=timing.overruns,
        compute_mean_ms=float(compute.mean()) if compute.size else math.nan,
        compute_p99_ms=float(np.percentile(compute, 99)) if compute.size else math.nan,
        tick_busy_mean_ms=float(np.mean(loop.busy_s) * 1e3) if loop.busy_s else math.nan,
        tick_busy_p99_ms=float(np.percentile(loop.busy_s, 99) * 1e3) if loop.busy_s else math.nan,
        faults=[str(f) for f in loop.faults],
        state=loop.state.value,
        off_acknowledged=dict(zip(SIDES, motors.off_acknowledged)),
    )


def format_summary(summary: dict) -> str:
    acks = ", ".join(f"{side} {'acknowledged' if ok else 'NOT acknowledged (its watchdog cuts it)'}"
                     for side, ok in summary["off_acknowledged"].items())
    return (f"summary: {summary['ticks']} ticks, period mean {summary['period_mean_ms']:.3f} ms, "
            f"period error mean {summary['period_error_mean_ms']:.3f} ms / "
            f"p99 {summary['period_error_p99_ms']:.3f} ms, "
            f"overruns {summary['overruns']}, compute mean {summary['compute_mean_ms']:.3f} ms / "
            f"p99 {summary['compute_p99_ms']:.3f} ms, faults: {'; '.join(summary['faults']) or 'none'}; "
            f"motor off: {acks}")
