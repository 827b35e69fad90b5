"""deploy_exo.py safety details found in review: loop stalls, re-arming, the zero, settings that would switch a
check off, the side signs of the motor current, the order of the pipeline, and the CAN reply handling."""

import dataclasses
import itertools
import math
import threading
import time
import types
from pathlib import Path

import can
import numpy as np
import pytest

import deploy_exo as d
import exo_device.operator as op
import exo_device.x8_motors as x8
from test_deploy_safety import FakeMotors, ScriptedController


class StandingMotors(FakeMotors):
    """Both motors still at ``angle_deg`` (zero speed), or answering only on the sides in ``answering``."""

    def __init__(self, angle_deg=0.0):
        super().__init__()
        self.angle_counts = round(angle_deg * 100)
        self.answering = [True, True]

    def poll(self):
        self.k += 1
        out = [x8.MotorSample(angle_counts=self.angle_counts + (self.k % 3), speed_dps=0, iq_a=0.0, temp_c=30,
                             voltage_v=48.0, error_flags=0) for _ in (0, 1)]
        return [s if ok else None for s, ok in zip(out, self.answering)]


def constant_loop(motors, u=(0.8, -0.8), limit=10.0, kt=2.5, rate=150.0, **settings):
    settings = dict(dict(zero_ticks=0, ramp_s=0.1), **settings)
    return d.DeployLoop(motors, ScriptedController([u] * 1000), d.TorqueShaper(limit, kt, rate),
                        d.Calibration([0.0, 0.0], (1, 1), kt), d.LoopSettings(**settings))


def torque(counts, kt=2.5):
    return np.array([d.torque_of_counts(c, kt) for c in counts])


# ---- a loop stall longer than the motors' own watchdog ------------------------------------------------
def test_stall_longer_than_the_motor_watchdog_soft_starts_again():
    motors = FakeMotors()
    loop = constant_loop(motors)
    for _ in range(20):
        assert loop.tick(0.02)
    assert loop.state is op.LoopState.ASSIST
    np.testing.assert_allclose(torque(motors.commands[-1]), [8.0, -8.0], atol=0.03)
    assert loop.tick(0.4)  # 400 ms without a tick: the motors' 100 ms watchdog has cut them out
    assert loop.state is op.LoopState.RAMP
    first = torque(motors.commands[-1])
    assert np.all(np.abs(first) <= 0.2 * 8.0 + 0.03)  # the first ramp step (gain dt/ramp_s = 0.2), not 8 N m
    for _ in range(3):
        loop.tick(0.02)
    assert np.all(np.abs(torque(motors.commands[-1])) > np.abs(first))  # and it rises again
    assert loop.faults == []


def test_stall_within_the_watchdog_keeps_assisting_and_stall_during_fade_switches_off():
    motors = FakeMotors()
    loop = constant_loop(motors)
    for _ in range(20):
        loop.tick(0.02)
    loop.tick(0.08)  # late, but the motors are still on: no jump is possible, keep going
    assert loop.state is op.LoopState.ASSIST
    loop.request_stop("SIGINT")
    loop.tick(0.02)
    assert loop.state is op.LoopState.FADE
    offs = motors.offs
    assert loop.tick(0.5) is False and loop.state is op.LoopState.OFF and motors.offs == offs + 1


# ---- re-arming --------------------------------------------------------------------------------------------
def test_operator_reset_waits_for_fresh_readings_from_both_motors():
    motors = StandingMotors(0.0)
    loop = constant_loop(motors, stale_ticks=3, exit_on_fault=False)
    for _ in range(5):
        loop.tick(0.02)
    assert motors.commands
    loop._latch(d.Fault("send_failed", "test"))
    motors.answering = [False, True]  # the right motor went silent while the fault was latched
    for _ in range(3):
        loop.tick(0.02)
    sent = len(motors.commands)
    loop.operator_reset()
    for _ in range(6):
        loop.tick(0.02)
    assert len(motors.commands) == sent  # no torque from the right hip's pre-fault reading
    assert loop.state is op.LoopState.FAULT and loop.fault.code == "stale_reply"


# ---- the zero -----------------------------------------------------------------------------------------------
def test_no_zero_on_start_needs_calibrated_offsets():
    with pytest.raises(d.ConfigError, match="zero-offsets-deg"):
        d.validate(d.Args(limit_nm=10.0, controller="zero", zero_on_start=False))
    d.validate(d.Args(limit_nm=10.0, controller="zero", zero_on_start=False, zero_offsets_deg=(12.0, -3.0)))


def test_arming_refuses_a_wearer_not_at_the_zero():
    motors = StandingMotors(30.0)  # fixed offsets 0 while the motors read 30 deg: a wrong zero
    loop = constant_loop(motors)
    assert loop.tick(0.02) is False
    assert loop.fault.code == "not_standing" and "30.0 deg" in loop.fault.message
    assert motors.commands == [] and motors.offs >= 1
    ok = StandingMotors(2.0)
    loop = constant_loop(ok)
    for _ in range(3):
        assert loop.tick(0.02)
    assert ok.commands and loop.faults == []


def test_standing_zero_must_agree_with_the_calibrated_offsets():
    motors = StandingMotors(25.0)  # standing, but 25 deg away from the calibrated zero (e.g. leaning)
    loop = constant_loop(motors, zero_ticks=5, reference_zero_deg=(0.0, 0.0), zero_tolerance_deg=10.0)
    for _ in range(10):
        if not loop.tick(0.02):
            break
    assert loop.fault.code == "zeroing_failed" and "calibrated" in loop.fault.message
    assert motors.commands == []
    close = StandingMotors(4.0)
    loop = constant_loop(close, zero_ticks=5, reference_zero_deg=(0.0, 0.0), zero_tolerance_deg=10.0)
    for _ in range(10):
        loop.tick(0.02)
    assert loop.faults == [] and close.commands


# ---- settings that would switch a check off ---------------------------------------------------------------
@pytest.mark.parametrize("overrides,message", [
    (dict(temp_max_c=math.nan), "--temp-max-c"),
    (dict(temp_max_c=500.0), "--temp-max-c"),
    (dict(stale_ticks=100000), "--stale-ticks"),
    (dict(angle_window_deg=(-180.0, 180.0)), "range of motion"),
    (dict(velocity_max_deg_s=1e9), "--velocity-max-deg-s"),
    (dict(rate_limit_nm_per_s=1e9), "--rate-limit-nm-per-s"),
    (dict(frozen_s=1e6), "--frozen-s"),
    (dict(kt_nm_per_a=1.5), "torque constant"),
])
def test_settings_that_would_disable_a_check_are_refused(overrides, message):
    with pytest.raises(d.ConfigError, match=message):
        d.validate(d.Args(limit_nm=10.0, controller="zero", **overrides))


# ---- signs, quantisation, order ------------------------------------------------------------------------------
def test_motor_current_carries_each_side_sign():
    motors = FakeMotors()
    kt = 2.5
    loop = d.DeployLoop(motors, ScriptedController([(0.5, 0.5)] * 50), d.TorqueShaper(10.0, kt, 1e3),
                        d.Calibration([0.0, 0.0], (-1, 1), kt), d.LoopSettings(zero_ticks=0, ramp_s=0.1))
    for _ in range(10):
        loop.tick(0.02)
    hip_counts = np.trunc(np.array([5.0, 5.0]) / kt * 100)
    assert motors.commands[-1] == [-hip_counts[0], hip_counts[1]]  # flexion torque = negative current on a -1 side
    np.testing.assert_allclose(loop.commanded_torque_nm, [5.0, 5.0])


def test_quantising_truncates_toward_zero():
    shaper = d.TorqueShaper(limit_nm=10.0, kt_nm_per_a=3.0, rate_limit_nm_per_s=1e3)
    cmd = shaper.shape([0.5, -0.5], 1.0)  # 5 N m / 3 N m/A = 1.6667 A: 166 counts, not the rounded 167
    assert list(cmd.iq_counts) == [166, -166]


def test_soft_start_comes_before_the_rate_limit():
    shaper = d.TorqueShaper(limit_nm=10.0, kt_nm_per_a=2.5, rate_limit_nm_per_s=150.0)  # 3 N m per tick
    # gain first: 10 x 0.25 = 2.5 N m, inside the rate limit; rate limit first would give 3 x 0.25 = 0.75
    np.testing.assert_allclose(shaper.shape([1.0, -1.0], 0.25).tau_nm, [2.5, -2.5])


# ---- CAN reply handling ------------------------------------------------------------------------------------
def _pair(channel):
    bus = can.Bus(interface="virtual", channel=channel)
    return bus, x8.MotorPair(bus, (1, 2), 0.004)


def test_replies_return_by_their_deadline_on_a_babbling_bus(monkeypatch):
    channel = f"babble-{time.monotonic_ns()}"
    bus, motors = _pair(channel)
    talker = can.Bus(interface="virtual", channel=channel)
    # the module's clock advances 0.1 ms per reading, whatever the host does: the deadline is counted in
    # frames read, so a stalled test process cannot make it look missed (or kept)
    fake_now = itertools.count()
    monkeypatch.setattr(x8, "time", types.SimpleNamespace(perf_counter=lambda: next(fake_now) * 1e-4))
    n_queued = 20000
    try:
        # a motor left in active-reply mode (or a second tool on the bus): 20 000 unwanted replies queued
        frame = can.Message(arbitration_id=x8.reply_id(1), data=bytes([0x9A, 0, 0, 0, 0, 0, 0, 0]),
                            is_extended_id=False)
        for _ in range(n_queued):
            talker.send(frame)
        got = motors._replies({(0, x8.CMD_READ_ANGLE)}, 0.004)
        left = 0
        while bus.recv(timeout=0.0) is not None:
            left += 1
    finally:
        talker.shutdown()
        bus.shutdown()
    # 4 ms asked = 40 clock readings: the clock is read on every pass, so at most 40 frames were taken
    assert got == {} and n_queued - 40 <= left < n_queued


def test_a_late_reply_from_an_earlier_tick_is_not_taken_as_fresh():
    channel = f"late-{time.monotonic_ns()}"
    bus, motors = _pair(channel)
    other = can.Bus(interface="virtual", channel=channel)
    try:
        # replies of motor 1 to all three polls, arriving before this tick's poll (i.e. late ones)
        for cmd in x8.POLL_COMMANDS:
            other.send(can.Message(arbitration_id=x8.reply_id(1), data=bytes([cmd, 30, 0, 0, 0, 0, 0, 0]),
                                   is_extended_id=False))
        time.sleep(0.01)
        samples = motors.poll()  # nobody answers this tick's requests
    finally:
        other.shutdown()
        bus.shutdown()
    assert samples == [None, None]


def test_a_motor_that_does_not_accept_the_watchdog_value_stops_the_start():
    channel = f"wd-{time.monotonic_ns()}"
    bus, motors = _pair(channel)
    responder = can.Bus(interface="virtual", channel=channel)
    stop = threading.Event()

    def answer():
        while not stop.is_set():
            msg = responder.recv(timeout=0.01)
            if msg is None or msg.arbitration_id not in (x8.request_id(1), x8.request_id(2)):
                continue
            data = bytearray(msg.data)
            if data[0] == x8.CMD_SET_WATCHDOG:
                data[4:8] = (500).to_bytes(4, "little")  # echoes 500 ms, not what was asked
            responder.send(can.Message(arbitration_id=msg.arbitration_id + 0x100, data=bytes(data),
                                       is_extended_id=False))

    th = threading.Thread(target=answer, daemon=True)
    th.start()
    try:
        with pytest.raises(x8.SetupError, match="watchdog to 500 ms"):
            motors.start(100)
    finally:
        stop.set()
        th.join()
        responder.shutdown()
        bus.shutdown()


# ---- one source for the fault codes and the safety settings ------------------------------------------------
def test_every_fault_the_loop_can_raise_is_a_listed_fault_code():
    import ast
    tree = ast.parse(Path(d.__file__).read_text())
    raised = {node.args[0].value for node in ast.walk(tree)
              if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "Fault"
              and node.args and isinstance(node.args[0], ast.Constant)}
    assert raised and raised <= set(d.FAULT_CODES), raised - set(d.FAULT_CODES)
    assert "not_standing" in d.FAULT_CODES and set(d.INJECTABLE_FAULTS) <= set(d.FAULT_CODES)
    assert len(set(d.FAULT_CODES)) == len(d.FAULT_CODES)


def test_args_and_loop_settings_take_their_defaults_from_the_one_table():
    args = d.Args()
    for flag, setting in d.SAFETY_SETTINGS.items():
        assert d.setting_value(args, flag) == setting.default, flag
    built, plain = dataclasses.asdict(args.loop_settings()), dataclasses.asdict(d.LoopSettings())
    assert built == plain  # what the command line gives by default is what LoopSettings() holds
    assert plain["frozen_ticks"] == round(d.default("--frozen-s") / d.CONTROL_DT_S)
    assert plain["motor_watchdog_s"] == d.default("--motor-watchdog-ms") / 1e3


SCALAR_SETTINGS = [f for f in d.SAFETY_SETTINGS if f != "--angle-window-deg"]


@pytest.mark.parametrize("flag", SCALAR_SETTINGS)
def test_each_range_is_enforced_at_both_ends(flag):
    """The default passes; each finite end passes if closed and is refused if open; beyond it is refused."""
    setting = d.SAFETY_SETTINGS[flag]
    field = d._SETTING_FIELDS.get(flag, flag[2:].replace("-", "_"))
    message = "torque constant" if flag == "--kt" else flag
    as_type = int if isinstance(setting.default, int) else float
    step = 1 if as_type is int else 1e-3

    def validate(value):
        d.validate(d.Args(limit_nm=10.0, controller="zero", **{field: as_type(value)}))

    validate(setting.default)
    for end, is_open, beyond in ((setting.lo, setting.lo_open, setting.lo - step),
                                 (setting.hi, setting.hi_open, setting.hi + step)):
        if not math.isfinite(end):
            continue
        if is_open:
            with pytest.raises(d.ConfigError, match=message):
                validate(end)
        else:
            validate(end)
        with pytest.raises(d.ConfigError, match=message):
            validate(beyond)
    if as_type is float:
        with pytest.raises(d.ConfigError, match=message):
            validate(math.nan)


def test_angle_window_bounds():
    lo, hi = d.SAFETY_SETTINGS["--angle-window-deg"].lo, d.SAFETY_SETTINGS["--angle-window-deg"].hi
    d.validate(d.Args(limit_nm=10.0, controller="zero", angle_window_deg=(lo, hi)))
    for window in ((lo - 1, 70.0), (-35.0, hi + 1)):
        with pytest.raises(d.ConfigError, match="range of motion"):
            d.validate(d.Args(limit_nm=10.0, controller="zero", angle_window_deg=window))
