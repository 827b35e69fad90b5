"""The dry run's stand-ins for the device: two simulated MyActuator X8-25 and the faults ``--inject`` makes happen.

``deploy_exo.py --dry-run`` runs the device's own loop against ``SimulatedX8Motors``, a thread answering on
python-can's in-process ``virtual`` bus, moved by a scripted walking wearer; ``--inject FAULT`` makes one fault
happen ``--inject-at`` seconds after arming (``FaultInjector``). deploy_exo imports this module only on that path
(``open_bus``, ``run_session``), so the device never loads it; the tests import it directly.

The motor's side of the protocol (SPEC §8) uses the IDs, command bytes and frame layouts of
``exo_device.x8_motors``, the host's codec; the SPEC's worked frames, checked byte for byte in
``tests/test_deploy_codec.py``, keep that codec right for both ends.
"""

from __future__ import annotations

import itertools
import math
import os
import threading
import time
from typing import Callable, Literal, Optional

import can
import numpy as np

from exo_device.contract import CONTROL_DT_S
from exo_device.x8_motors import (
    ANGLE_COUNTS_PER_DEG, CMD_MOTOR_OFF, CMD_READ_ANGLE, CMD_READ_STATUS1, CMD_READ_STATUS2, CMD_SET_WATCHDOG,
    CMD_TORQUE, FRAME_ANGLE, FRAME_STATE, FRAME_STATUS1, FRAME_TORQUE, FRAME_U32, INT16_MAX, REPLY_BASE_ID,
    REQUEST_BASE_ID,
)


# --------------------------------------------------------------------------------------------------
# Simulated X8-25 motors: a thread answering on python-can's virtual bus
# --------------------------------------------------------------------------------------------------
SIM_FAULTS = ("stale_reply", "frozen_encoder", "angle_window", "velocity_window", "over_temperature", "motor_error")
# What FaultInjector makes happen: the motors' faults, a failed send and a non-finite controller output. The same
# names, in the same order, as deploy_exo.INJECTABLE_FAULTS (the --inject choices); a test keeps the two equal.
INJECTABLE_FAULTS = SIM_FAULTS + ("send_failed", "non_finite_output")

OVER_CURRENT_FLAG = 0x0010  # what motor_error sets in 0x9A (one of exo_device.x8_motors.ERROR_FLAGS)
SIM_WALK_AFTER = ("start", "torque", "polls")  # what starts the simulated wearer's walk (SimulatedX8Motors)


class SimulatedX8Motors:
    """Two X8-25 worn by a simulated walker: standing still, then hip flexion ``mean + amplitude *
    sin(2 pi f t)`` (left half a cycle later), faded in over one second.

    The wearer stands until ``stand_s`` seconds after the event ``walk_after`` names:

    * ``"start"``: ``start()``, on the simulation's clock (for tests that drive ``clock`` themselves);
    * ``"torque"``: the first 0xA1 it receives. The loop commands torque only once it has zeroed and checked
      the standing pose, so the wearer stands through both however long the host stalls the process (a
      wall-clock start would race the zero, which lasts a number of ticks: a stalled process loses wall time
      without ticks, and the wearer would walk off while the loop still zeroes);
    * ``"polls"``: the ``walk_after_polls``-th angle request (0x92) to a motor, for ``--calibrate``, which never
      commands torque; ticks, not seconds, so a stall cannot bring it forward either.

    Answers 0xA1, 0x92, 0x9A, 0x9C, 0x80 and 0xB3 like the motor, echoes the commanded current, honours its
    comm watchdog (output off when no command arrives in time, on the wall clock like the real one) and can be
    made to misbehave (``inject``).
    """

    def __init__(self, channel: str, motor_ids: tuple[int, int] = (1, 2), signs: tuple[int, int] = (1, 1),
                 zero_deg: tuple[float, float] = (123.45, -67.89), stand_s: float = 1.5,
                 walk_after: Literal["start", "torque", "polls"] = "start", walk_after_polls: int = 0,
                 stride_hz: float = 0.9, amplitude_deg: float = 25.0, mean_deg: float = 5.0,
                 temp_c: int = 35, voltage_v: float = 48.0, clock: Callable[[], float] = time.perf_counter) -> None:
        if walk_after not in SIM_WALK_AFTER:
            raise ValueError(f"walk_after {walk_after!r}: choose from {SIM_WALK_AFTER}")
        if walk_after == "polls" and walk_after_polls < 1:
            raise ValueError(f"walk_after 'polls' needs walk_after_polls >= 1, got {walk_after_polls}")
        self.channel, self.ids, self.signs, self.zero_deg = channel, tuple(motor_ids), signs, zero_deg
        self.stand_s, self.stride_hz, self.amplitude_deg, self.mean_deg = stand_s, stride_hz, amplitude_deg, mean_deg
        self.walk_after, self.walk_after_polls = walk_after, walk_after_polls
        # simulation time (s after start()) at which the walk begins; None: standing until walk_after happens
        self.walk_from_s: Optional[float] = stand_s if walk_after == "start" else None
        self.angle_polls = [0, 0]  # 0x92 requests received per motor
        self.temp_c, self.voltage_v, self.clock = temp_c, voltage_v, clock
        self.faults: list[set[str]] = [set(), set()]
        self.frozen_counts: list[Optional[int]] = [None, None]
        self.frozen_speed = [False, False]  # frozen_encoder with the speed reading stuck at zero as well
        self.enabled = [False, False]
        self.iq_counts = [0, 0]
        self.watchdog_ms = [0, 0]
        self.watchdog_trips = [0, 0]
        self.off_received: list[int] = []  # motor ids, in order, of every 0x80 seen
        self.torque_commands = [0, 0]
        self._last_rx = [0.0, 0.0]
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    def __enter__(self) -> "SimulatedX8Motors":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        self._bus = can.Bus(interface="virtual", channel=self.channel,
                            can_filters=[{"can_id": REQUEST_BASE_ID + m, "can_mask": 0x7FF, "extended": False}
                                         for m in self.ids])
        self._t0 = self.clock()
        self._thread = threading.Thread(target=self._run, name="sim-x8", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._bus.shutdown()

    def inject(self, fault: str, side: int, *, speed_too: bool = False) -> None:
        """Make ``fault`` happen on ``side``. ``frozen_encoder`` sticks the 0x92 angle at its present value while
        0x9C still reports the hip's speed; with ``speed_too`` the speed reads 0 as well (the slow case)."""
        if fault not in SIM_FAULTS:
            raise ValueError(f"{fault!r} is not a motor-side fault; choose from {SIM_FAULTS}")
        if fault == "frozen_encoder":
            self.frozen_counts[side] = self._angle_counts(side, self.clock() - self._t0)
            self.frozen_speed[side] = speed_too
        self.faults[side].add(fault)

    def clear_faults(self) -> None:
        self.faults = [set(), set()]
        self.frozen_counts = [None, None]
        self.frozen_speed = [False, False]

    # ---- the walker ----
    def hip_deg(self, side: int, t: float) -> tuple[float, float]:
        """Hip flexion angle (deg) and velocity (deg/s) at t s after start()."""
        # Standing is never perfectly still: slow sway plus a small physiological tremor (~7 Hz).
        sway = 0.2 * math.sin(2 * math.pi * 0.3 * t) + 0.03 * math.sin(2 * math.pi * 7.3 * t)
        dsway = 0.2 * 2 * math.pi * 0.3 * math.cos(2 * math.pi * 0.3 * t) + 0.03 * 2 * math.pi * 7.3 * math.cos(
            2 * math.pi * 7.3 * t)
        walk_from = self.walk_from_s  # read once: the motors' thread may set it meanwhile
        tw = -1.0 if walk_from is None else t - walk_from
        if tw <= 0:
            return sway, dsway
        x = min(tw, 1.0)
        env, denv = 3 * x * x - 2 * x ** 3, (6 * x - 6 * x * x if tw < 1.0 else 0.0)  # smoothstep fade-in
        w = 2 * math.pi * self.stride_hz
        phase = w * tw + (math.pi if side == 1 else 0.0)
        gait = self.mean_deg + self.amplitude_deg * math.sin(phase)
        return sway + env * gait, dsway + denv * gait + env * self.amplitude_deg * w * math.cos(phase)

    def _kinematics(self, side: int, t: float) -> tuple[float, float]:
        q, dq = self.hip_deg(side, t)
        if "angle_window" in self.faults[side]:
            q = 100.0  # e.g. the cuff slipped or the wearer fell
        if "velocity_window" in self.faults[side]:
            dq = 900.0
        return q, dq

    def _angle_counts(self, side: int, t: float) -> int:
        q, _ = self._kinematics(side, t)
        return round((self.zero_deg[side] + self.signs[side] * q) * ANGLE_COUNTS_PER_DEG)

    def _speed_dps(self, side: int, t: float) -> int:
        if "frozen_encoder" in self.faults[side] and self.frozen_speed[side]:
            return 0
        return max(-INT16_MAX, min(INT16_MAX, round(self.signs[side] * self._kinematics(side, t)[1])))

    # ---- the protocol ----
    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self._bus.recv(timeout=0.005)
            now = self.clock()
            if (msg is not None and not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame)
                    and len(msg.data) == 8):
                side = self.ids.index(msg.arbitration_id - REQUEST_BASE_ID)
                self._last_rx[side] = now
                reply = self._answer(side, bytes(msg.data), now - self._t0)
                if reply is not None and "stale_reply" not in self.faults[side]:
                    self._bus.send(can.Message(arbitration_id=REPLY_BASE_ID + self.ids[side], data=reply,
                                               is_extended_id=False))
            for side in (0, 1):  # the motor's own comm watchdog
                wd = self.watchdog_ms[side]
                if wd and self.enabled[side] and now - self._last_rx[side] > wd / 1000.0:
                    self.enabled[side], self.iq_counts[side] = False, 0
                    self.watchdog_trips[side] += 1

    def _answer(self, side: int, data: bytes, t: float) -> Optional[bytes]:
        cmd = data[0]
        temp = 90 if "over_temperature" in self.faults[side] else self.temp_c
        if cmd == CMD_READ_ANGLE:
            self.angle_polls[side] += 1
        if self.walk_from_s is None and (
                (self.walk_after == "torque" and cmd == CMD_TORQUE)
                or (self.walk_after == "polls" and self.angle_polls[side] >= self.walk_after_polls)):
            self.walk_from_s = t + self.stand_s  # set before this request is answered: its reply still stands
        if cmd == CMD_TORQUE:
            self.iq_counts[side] = FRAME_TORQUE.unpack(data)[1]
            self.enabled[side] = True
            self.torque_commands[side] += 1
        if cmd in (CMD_TORQUE, CMD_READ_STATUS2):
            angle_deg = self._reported_angle_counts(side, t) / ANGLE_COUNTS_PER_DEG
            return FRAME_STATE.pack(cmd, temp, self.iq_counts[side] if self.enabled[side] else 0,
                                     self._speed_dps(side, t), max(-INT16_MAX, min(INT16_MAX, round(angle_deg))))
        if cmd == CMD_READ_ANGLE:
            return FRAME_ANGLE.pack(cmd, self._reported_angle_counts(side, t))
        if cmd == CMD_READ_STATUS1:
            flags = OVER_CURRENT_FLAG if "motor_error" in self.faults[side] else 0
            return FRAME_STATUS1.pack(cmd, temp, round(self.voltage_v * 10), flags)
        if cmd == CMD_MOTOR_OFF:
            self.enabled[side], self.iq_counts[side] = False, 0
            self.off_received.append(self.ids[side])
            return data
        if cmd == CMD_SET_WATCHDOG:
            self.watchdog_ms[side] = FRAME_U32.unpack(data)[1]
            return data
        return None  # commands the X8-25 has but this loop never sends

    def _reported_angle_counts(self, side: int, t: float) -> int:
        frozen = self.frozen_counts[side]
        return frozen if frozen is not None and "frozen_encoder" in self.faults[side] else self._angle_counts(side, t)


class NonFiniteOutput:
    """Wraps a controller; once ``active``, its output is [nan, inf] (dry-run fault injection)."""

    def __init__(self, controller) -> None:
        self.inner, self.active, self.name = controller, False, controller.name

    def reset(self, hip: np.ndarray) -> None:
        self.inner.reset(hip)

    def __call__(self, hip: np.ndarray) -> np.ndarray:
        u = self.inner(hip)
        return np.array([math.nan, math.inf]) if self.active else u


class FaultInjector:
    """Makes one fault happen at a given tick after arming (dry run only). ``DeployLoop`` calls ``before_tick``."""

    def __init__(self, fault: str, at_armed_tick: int, side: int, sim: SimulatedX8Motors,
                 controller: Optional[NonFiniteOutput] = None) -> None:
        if fault not in INJECTABLE_FAULTS:
            raise ValueError(f"fault {fault!r} cannot be injected; choose from {INJECTABLE_FAULTS}")
        self.fault, self.at_armed_tick, self.side = fault, at_armed_tick, side
        self.sim, self.controller = sim, controller
        self.injected_at_tick: Optional[int] = None

    def before_tick(self, loop) -> None:
        """``loop``: the ``deploy_exo.DeployLoop`` about to run a tick."""
        if self.injected_at_tick is not None or not loop.armed:
            return
        if loop.armed_ticks < self.at_armed_tick:
            return
        self.injected_at_tick = loop.tick_index
        if self.fault in SIM_FAULTS:
            self.sim.inject(self.fault, self.side)
        elif self.fault == "send_failed":
            loop.motors.bus.fail_next_torque_send = True
        elif self.fault == "non_finite_output":
            self.controller.active = True


class DryRunBus:
    """The loop's end of the virtual bus. Told to (``send_failed``), it refuses the next torque frame (0xA1) as a
    full transmit queue would, so the loop meets the failure where it would on the device: in ``bus.send``."""

    def __init__(self, bus: can.BusABC) -> None:
        self._bus, self.fail_next_torque_send = bus, False

    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        if self.fail_next_torque_send and msg.data[0] == CMD_TORQUE:
            self.fail_next_torque_send = False
            raise can.CanOperationError("injected send failure")
        self._bus.send(msg, timeout=timeout)

    def recv(self, timeout: Optional[float] = None) -> Optional[can.Message]:
        return self._bus.recv(timeout=timeout)

    def shutdown(self) -> None:
        self._bus.shutdown()


# --------------------------------------------------------------------------------------------------
# What deploy_exo asks of a dry run (``args`` is its ``Args``)
# --------------------------------------------------------------------------------------------------
_dry_run_channels = itertools.count()


def open_dry_run(args, channel: Optional[str], can_filters: list[dict]) -> tuple[DryRunBus, SimulatedX8Motors]:
    """``deploy_exo.open_bus`` for ``--dry-run``: the loop's end of a virtual bus on a fresh channel (filtered as
    on the device) and the simulated motors answering on it, started by the caller's ``with``."""
    channel = channel or f"smat-dry-run-{os.getpid()}-{next(_dry_run_channels)}"
    ids = (args.right_id, args.left_id)
    zero = args.zero_offsets_deg if args.zero_offsets_deg is not None else (123.45, -67.89)
    if args.calibrate:  # no torque ever: the wearer walks half a second's ticks after the zero's
        zero_ticks = max(1, round(args.zero_s / CONTROL_DT_S))  # as deploy_exo.seconds_to_ticks
        walk = dict(walk_after="polls", walk_after_polls=zero_ticks + 25, stand_s=0.0)
    else:  # stands through the zero and the arming check, then 0.5 s more once the first torque comes
        walk = dict(walk_after="torque", stand_s=0.5)
    sim = SimulatedX8Motors(channel, ids, (args.sign_right, args.sign_left), zero, **walk)
    return DryRunBus(can.Bus(interface="virtual", channel=channel, can_filters=can_filters)), sim


def inject_fault(args, controller, sim: SimulatedX8Motors) -> tuple[object, FaultInjector]:
    """``--inject``: the controller to run (wrapped, for ``non_finite_output``) and the injector striking
    ``--inject-at`` seconds after arming on ``--inject-side``."""
    if args.inject == "non_finite_output":
        controller = NonFiniteOutput(controller)
    side = ("right", "left").index(args.inject_side)
    injector = FaultInjector(args.inject, round(args.inject_at_s / CONTROL_DT_S), side, sim,
                             controller if isinstance(controller, NonFiniteOutput) else None)
    return controller, injector
