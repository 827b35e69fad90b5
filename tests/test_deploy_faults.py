"""Fault injection and dry runs on python-can's virtual bus, watched by a second bus on the same channel.

Each injected fault must give, at the tick that detects it: zero commanded torque, 0x80 to both motor IDs
on the bus before any further poll, a latched fault state and its cause in the log, and no traceback.
"""

import csv
import itertools
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

import deploy_exo as d
import exo_device.operator as op
import exo_device.sim
import exo_device.x8_motors as x8
from exo_device.contract import EXO_OBS_DIM, ExoObsHistory, ExoPolicy

ROOT = Path(d.__file__).resolve().parent
TORQUE_STATES = ("ramp", "assist", "fade")
_channels = itertools.count()


def dry_args(tmp_path, **overrides) -> d.Args:
    # stale_ticks 10 outside the stale test: this CI VM sometimes stalls a thread for ~0.1 s; yes: no operator
    # at a terminal confirms the arming (tests/test_deploy_operator.py has the dialogue)
    base = dict(limit_nm=10.0, dry_run=True, controller="dofc", zero_s=0.3, ramp_s=0.3, duration_s=2.5,
                frozen_s=0.3, stale_ticks=10, reply_timeout_ms=8.0, log=tmp_path / "run.csv", yes=True)
    args = d.Args(**{**base, **overrides})
    d.validate(args)
    return args


def read_log(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


class Sniffer:
    """A second virtual bus on the loop's channel: sees every frame of the loop and the motors."""

    def __init__(self):
        self.channel = f"deploy-test-{os.getpid()}-{next(_channels)}"
        self.bus = can.Bus(interface="virtual", channel=self.channel)

    def frames(self):
        out = []
        while (m := self.bus.recv(timeout=0.0)) is not None:
            out.append(m)
        self.bus.shutdown()
        return out


def requests(frames, cmd):
    return [m.arbitration_id for m in frames if m.arbitration_id in (0x141, 0x142) and m.data[0] == cmd]


def run_dry(args, install_signals=False):
    sniffer = Sniffer()
    result = d.run_session(args, channel=sniffer.channel, install_signals=install_signals)
    return result, sniffer.frames(), read_log(args.log)


def assert_switched_off_right_after_last_torque_frame(frames, polls_between_max):
    """After the last 0xA1: both motors get 0x80, with at most one tick's polls in between (within one tick)."""
    sent = [m for m in frames if m.arbitration_id in (0x141, 0x142)]
    last_a1 = max(i for i, m in enumerate(sent) if m.data[0] == 0xA1)
    after = sent[last_a1 + 1:]
    first_off = next(i for i, m in enumerate(after) if m.data[0] == 0x80)
    assert len(after[:first_off]) <= polls_between_max
    assert all(m.data[0] in x8.POLL_COMMANDS for m in after[:first_off])
    assert {m.arbitration_id for m in after[first_off:first_off + 2]} == {0x141, 0x142}
    assert all(m.data[0] != 0xA1 for m in after)


def fresh_ticks(rows, side, start):
    """Ticks >= start at which motor `side` (0 right, 1 left) answered all its polls."""
    return [int(r["tick"]) for r in rows if int(r["tick"]) >= start and r["fresh"][side] != "-"]


def frozen_encoder_tick(rows, args, side=0):
    """The tick at which the frozen-encoder rules fire on the right hip's readings as logged: fast, the angle
    unchanged on FROZEN_MOVING_TICKS fresh readings in a row while the motor's speed reads over
    FROZEN_MOVING_SPEED_DPS; slow, unchanged on round(frozen_s / dt) fresh readings. Replaying the log (equal
    0.01 deg counts give equal logged angles, integer deg/s speeds are recovered exactly) makes the expected
    tick independent of which ticks a stalled machine lost."""
    n_slow = round(args.frozen_s / d.CONTROL_DT_S)
    q_col, dq_col = ("q_r_rad", "dq_r_rad_s") if side == 0 else ("q_l_rad", "dq_l_rad_s")
    same = moving = 0
    last = None
    for r in rows:
        if r["state"] not in TORQUE_STATES + ("fault",) or r["fresh"][side] == "-":
            continue  # the check runs on armed ticks with a complete reply from that motor
        unchanged = r[q_col] == last
        speed_dps = abs(round(math.degrees(float(r[dq_col]))))
        same = same + 1 if unchanged else 0
        moving = moving + 1 if unchanged and speed_dps > d.FROZEN_MOVING_SPEED_DPS else 0
        last = r[q_col]
        if moving >= d.FROZEN_MOVING_TICKS or same >= n_slow:
            return int(r["tick"])
    return None


def torque_flowing_window(rows, n=10):
    """The n armed rows before the fault (the last row), or, where a loaded host stalled the loop longer than
    the motors' watchdog in them (logged "stall ...": the loop soft-starts again from zero torque, as it
    must), the n rows before that restart."""
    end = len(rows) - 1
    restarts = [i for i in range(end - n, end) if rows[i]["cause"].startswith("stall")]
    if restarts:
        end = restarts[-1]
    return rows[max(0, end - n):end]


def expected_detection(fault, rows, k, args):
    """The tick at which the loop must see the fault injected at the start of tick k (right motor)."""
    if fault in ("send_failed", "non_finite_output"):
        return k, k  # hits the loop itself at tick k
    if fault == "stale_reply":
        return k, k + args.stale_ticks - 1
    if fault == "frozen_encoder":
        tick = frozen_encoder_tick(rows, args)
        assert tick is not None and tick >= k  # fired, and not before the angle froze
        return tick, tick
    fresh = fresh_ticks(rows, 0, k)
    return fresh[0], fresh[0]  # the first reply after the injection shows it


@pytest.mark.parametrize("fault", d.INJECTABLE_FAULTS)
def test_injected_fault_latches_zero_torque_and_motors_off(fault, tmp_path, capsys):
    args = dry_args(tmp_path, inject=fault, inject_at_s=1.2, stale_ticks=3 if fault == "stale_reply" else 10)
    result, frames, rows = run_dry(args)

    assert result.exit_code == 3
    assert result.loop.state is op.LoopState.FAULT and result.loop.fault.code == fault  # latched
    k = result.injector.injected_at_tick
    lo, hi = expected_detection(fault, rows, k, args)
    last = rows[-1]
    assert last["state"] == "fault" and last["cause"].startswith(fault + ":")
    assert lo <= int(last["tick"]) <= hi
    assert float(last["tau_r_nm"]) == 0.0 and float(last["tau_l_nm"]) == 0.0
    assert np.all(result.loop.commanded_torque_nm == 0.0)
    before = rows[-11:-1]  # torque was flowing right up to the fault
    assert all(r["state"] in ("ramp", "assist") for r in before)
    assert max(abs(float(r["tau_r_nm"])) for r in torque_flowing_window(rows)) > 1.0
    if fault == "stale_reply":
        assert all(r["fresh"][0] == "-" for r in rows[-args.stale_ticks:])

    # The bus: one 0xA1 per motor per torque tick before the fault, none at or after it; then 0x80 to both.
    torque_ticks = sum(r["state"] in TORQUE_STATES for r in rows)
    assert requests(frames, 0xA1).count(0x141) == torque_ticks
    assert requests(frames, 0xA1).count(0x142) == torque_ticks
    assert_switched_off_right_after_last_torque_frame(frames, polls_between_max=2 * len(x8.POLL_COMMANDS))
    # The simulated motors heard it too (set-up's 0x80, the fault's, the exit's) and are off.
    assert result.sim.off_received.count(1) >= 3 and result.sim.off_received.count(2) >= 3
    assert not any(result.sim.enabled)

    captured = capsys.readouterr()
    assert "Traceback" not in captured.out + captured.err
    assert result.loop.internal_error_traceback is None


def test_cli_reports_a_fault_with_a_message_and_exit_status_3(tmp_path, capsys):
    code = d.main(["--dry-run", "--yes", "--limit", "8", "--controller", "dofc", "--zero-s", "0.3", "--ramp-s", "0.3",
                   "--inject", "motor_error", "--inject-at", "0.2", "--log", str(tmp_path / "f.csv"),
                   "--stale-ticks", "10"])
    captured = capsys.readouterr()
    assert code == 3
    assert "FAULT: motor_error: right motor (id 1) reports error flags 0x0010 (over-current)" in captured.err
    assert "simulated motors received 0x80 (motor off): id 1, id 2" in captured.out
    assert "Traceback" not in captured.out + captured.err


class ConstantController:
    name = "constant"

    def reset(self, hip):
        pass

    def __call__(self, hip):
        return np.array([0.5, -0.5])


def test_fault_stays_latched_until_an_operator_resets(tmp_path):
    sniffer = Sniffer()
    # walks from the first torque command on: the arming check sees a standing wearer however late it comes
    sim = exo_device.sim.SimulatedX8Motors(sniffer.channel, (1, 2), zero_deg=(10.0, 20.0), stand_s=0.0,
                                           walk_after="torque")
    bus = can.Bus(interface="virtual", channel=sniffer.channel)
    settings = d.LoopSettings(zero_ticks=0, ramp_s=0.1, stale_ticks=10, exit_on_fault=False)

    def ticks(loop, n):
        for _ in range(n):
            loop.tick()
            time.sleep(d.CONTROL_DT_S)

    with sim, x8.MotorPair(bus, (1, 2), 0.008) as motors:
        motors.start(100)
        loop = d.DeployLoop(motors, ConstantController(), d.TorqueShaper(10.0, 2.5, 1e3),
                            d.Calibration([10.0, 20.0], (1, 1), 2.5), settings)
        ticks(loop, 10)
        assert loop.state is op.LoopState.ASSIST and np.allclose(loop.commanded_torque_nm, [5.0, -5.0])
        with pytest.raises(RuntimeError):
            loop.operator_reset()  # nothing to reset

        sim.inject("over_temperature", 1)
        for _ in range(5):  # the first tick whose left reply arrives sees it (a VM stall may drop one)
            ticks(loop, 1)
            if loop.fresh[1]:
                break
            assert loop.state is op.LoopState.ASSIST
        assert loop.state is op.LoopState.FAULT and loop.fault.code == "over_temperature"
        assert np.all(loop.commanded_torque_nm == 0) and not any(sim.enabled)
        a1_at_fault = list(sim.torque_commands)
        sim.clear_faults()  # the cause goes away ...
        ticks(loop, 10)
        assert loop.state is op.LoopState.FAULT  # ... and the fault stays: no automatic re-arm
        assert sim.torque_commands == a1_at_fault and not any(sim.enabled)

        loop.operator_reset()
        ticks(loop, 1)
        assert loop.state is op.LoopState.RAMP  # fresh soft start
        assert sim.torque_commands == [n + 1 for n in a1_at_fault] and all(sim.enabled)
        assert 0 < abs(loop.commanded_torque_nm[0]) < 5.0
        ticks(loop, 10)
        assert loop.state is op.LoopState.ASSIST
    bus.shutdown()
    frames = sniffer.frames()
    assert requests(frames, 0x80).count(0x141) >= 3 and requests(frames, 0x80).count(0x142) >= 3


def test_crashed_computer_motor_watchdog_cuts_torque():
    """0xB3 is set at start, so motors that stop hearing from the loop switch themselves off. On the
    simulation's clock, so a stalled test process can neither trip the watchdog early nor hide a trip."""
    sniffer = Sniffer()
    clock = StepClock()
    sim = exo_device.sim.SimulatedX8Motors(sniffer.channel, (1, 2), clock=clock)
    bus = can.Bus(interface="virtual", channel=sniffer.channel)

    def wait_for(condition):
        deadline = time.monotonic() + 10
        while not condition() and time.monotonic() < deadline:
            time.sleep(0.002)
        return condition()

    with sim:
        motors = x8.MotorPair(bus, (1, 2), 0.2)
        motors.start(watchdog_ms=60)
        motors.command_current([200, 200])
        assert wait_for(lambda: sim.torque_commands == [1, 1])
        clock.t = 0.059  # just inside the watchdog: still on
        time.sleep(0.05)  # the motors' thread checks its watchdog every 5 ms
        assert all(sim.enabled) and sim.iq_counts == [200, 200] and sim.watchdog_trips == [0, 0]
        clock.t = 0.3  # the "crash": no 0x80, no more frames
        assert wait_for(lambda: sim.watchdog_trips == [1, 1])
        assert not any(sim.enabled) and sim.iq_counts == [0, 0]
    bus.shutdown()
    sniffer.frames()


# ---- the frozen encoder, on a simulated clock (the walker's phase and the ticks are the test's) ----
class StepClock:
    def __init__(self, t=0.0):
        self.t = t

    def __call__(self):
        return self.t


def _frozen_run(speed_too, frozen_ticks=25, max_ticks=60):
    """Walk, freeze the right 0x92 angle at peak hip speed, tick until a fault. Returns the loop, the tick at
    which the angle froze and the fault's tick."""
    sniffer = Sniffer()
    clock = StepClock()
    sim = exo_device.sim.SimulatedX8Motors(sniffer.channel, (1, 2), zero_deg=(10.0, 20.0), stand_s=0.0, clock=clock)
    bus = can.Bus(interface="virtual", channel=sniffer.channel)
    settings = d.LoopSettings(zero_ticks=0, ramp_s=0.1, stale_ticks=10, frozen_ticks=frozen_ticks,
                              arm_angle_max_deg=30.0)
    try:
        with sim, x8.MotorPair(bus, (1, 2), 0.2) as motors:  # 0.2 s reply timeout: a stalled VM loses no tick
            # two strides into the walk (its 1 s fade-in over), at phase 0: the right hip at its fastest, 141 deg/s
            clock.t = 2.0 / sim.stride_hz
            motors.start(1000)
            loop = d.DeployLoop(motors, ConstantController(), d.TorqueShaper(10.0, 2.5, 1e3),
                                d.Calibration([10.0, 20.0], (1, 1), 2.5), settings)
            frozen_at = None
            for k in range(max_ticks):
                clock.t += d.CONTROL_DT_S
                if k == 5:  # from this tick's reading on: stuck
                    sim.inject("frozen_encoder", 0, speed_too=speed_too)
                    frozen_at = k
                if not loop.tick(d.CONTROL_DT_S):
                    return loop, frozen_at, k
                assert loop.fresh == [True, True]
    finally:
        bus.shutdown()
        sniffer.frames()
    raise AssertionError(f"no fault in {max_ticks} ticks")


def test_frozen_angle_while_the_motor_reports_speed_faults_within_four_ticks():
    """0x92 stuck while 0x9C says the hip turns: the 3rd repeat of the reading (80 ms after it froze, 60 ms
    after the first frozen reading) faults, not the 1 s rule."""
    loop, frozen_at, fault_at = _frozen_run(speed_too=False)
    assert loop.fault.code == "frozen_encoder" and "while its speed reads" in loop.fault.message
    assert fault_at - frozen_at == d.FROZEN_MOVING_TICKS  # first frozen reading, then 3 repeats
    assert (fault_at - frozen_at + 1) * d.CONTROL_DT_S <= 0.1
    assert np.all(loop.commanded_torque_nm == 0)


def test_frozen_angle_and_speed_fault_after_frozen_s():
    """Both readings stuck (speed 0): only the slow rule can tell, after frozen_ticks repeats."""
    loop, frozen_at, fault_at = _frozen_run(speed_too=True, frozen_ticks=25)
    assert loop.fault.code == "frozen_encoder" and "for 25 ticks" in loop.fault.message
    assert "speed" not in loop.fault.message
    assert fault_at - frozen_at == 25


# ---- operator stop: SIGINT / SIGTERM ----
def _signal_when_assisting(sigs, armed_ticks):
    """Send signals to this process once the loop assists and has been armed for ``armed_ticks`` ticks (ticks,
    not seconds: a stalled host must not move the signal into the zero). A second signal follows as soon as
    the first has started the fade; ``sent_at_tick`` records the loop's tick index as each one is sent."""
    sent_at_tick = []

    def wait_for(condition):
        deadline = time.monotonic() + 30
        while not condition():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.002)
        return True

    def wait_and_signal():
        if not wait_for(lambda: isinstance(getattr(signal.getsignal(signal.SIGINT), "__self__", None),
                                           op.StopSignals)):
            return
        loop = signal.getsignal(signal.SIGINT).__self__.loop
        if not wait_for(lambda: loop.state is op.LoopState.ASSIST and loop.armed_ticks >= armed_ticks):
            return
        for i, sig in enumerate(sigs):
            if i and not wait_for(lambda: loop.state is op.LoopState.FADE):  # the first one is in effect
                return
            sent_at_tick.append(loop.tick_index)
            os.kill(os.getpid(), sig)
    t = threading.Thread(target=wait_and_signal, daemon=True)
    t.start()
    return t, sent_at_tick


@pytest.mark.parametrize("sigs", [[signal.SIGINT], [signal.SIGINT, signal.SIGINT]], ids=["fade", "second-stops-now"])
def test_sigint_fades_out_then_switches_both_motors_off(sigs, tmp_path, capsys):
    args = dry_args(tmp_path, duration_s=None, fade_s=0.5)
    handler_before = signal.getsignal(signal.SIGINT)
    thread, sent_at_tick = _signal_when_assisting(sigs, armed_ticks=55)  # 1.1 s armed: walking, assisting
    result, frames, rows = run_dry(args, install_signals=True)
    thread.join()
    assert len(sent_at_tick) == len(sigs)

    assert result.exit_code == 0 and result.loop.state is op.LoopState.OFF and result.loop.cause == "SIGINT"
    assert signal.getsignal(signal.SIGINT) is handler_before  # handlers restored
    fade = [r for r in rows if r["state"] == "fade"]
    assert rows[-1]["state"] == "off" and rows[-1]["cause"] == "SIGINT"
    assert float(rows[-1]["tau_r_nm"]) == 0.0 and float(rows[-1]["tau_l_nm"]) == 0.0
    assert fade and all(r["cause"] == "SIGINT" for r in fade)
    assert abs(float(fade[0]["tau_r_nm"])) > 0.1 or abs(float(rows[-len(fade) - 2]["tau_r_nm"])) > 0.1
    n_fade = round(args.fade_s / d.CONTROL_DT_S)
    # a loaded host that stalls the loop longer than the motors' watchdog during the fade ends it at once (the
    # motors may have cut out), at that stalled tick, after its polls
    cut_by_stall = float(rows[-1]["period_ms"]) > args.motor_watchdog_ms
    if len(sigs) == 1:
        # the tick whose gain reaches 0 is the "off" one, unless a stall cut the fade short
        assert len(fade) == n_fade - 1 or (cut_by_stall and len(fade) < n_fade - 1)
        assert all(float(r["period_ms"]) <= args.motor_watchdog_ms for r in fade[1:])
        for i, r in enumerate(fade):  # torque bounded by the falling gain
            assert abs(float(r["tau_r_nm"])) <= args.limit_nm * (1 - (i + 1) / n_fade) + 1e-6
    else:
        # the second Ctrl-C stops at once: off at the next tick that starts after it (its handler may run
        # in the tick under way, after that tick's stop check), well before the fade would have ended
        assert int(rows[-1]["tick"]) <= sent_at_tick[1] + 2
        assert len(fade) < n_fade - 1
    # Fade end: 0x80 in the same tick as the last 0xA1; a second Ctrl-C or a stall: at the next tick's poll.
    polls = 0 if len(sigs) == 1 and not cut_by_stall else 2 * len(x8.POLL_COMMANDS)
    assert_switched_off_right_after_last_torque_frame(frames, polls_between_max=polls)
    assert set(result.sim.off_received[-4:]) == {1, 2}
    captured = capsys.readouterr()
    assert "Traceback" not in captured.out + captured.err


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_to_the_command_line_process(sig, tmp_path):
    log = tmp_path / "run.csv"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "deploy_exo.py"), "--dry-run", "--yes", "--limit", "5", "--controller", "dofc",
         "--zero-s", "0.3", "--ramp-s", "0.3", "--log", str(log), "--stale-ticks", "10"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        banner = proc.stdout.readline()
        assert "zeroing" in banner
        # signal once the log (flushed every second) shows assistance: a time after the banner would fall
        # into the zero on a host that stalls the process for longer than the zero lasts
        deadline = time.monotonic() + 30
        while ",assist," not in (log.read_text() if log.exists() else "") and time.monotonic() < deadline:
            time.sleep(0.05)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    name = signal.Signals(sig).name
    assert proc.returncode == 0, err
    assert "Traceback" not in out + err
    assert f"stopped ({name}), both motors off (0x80)" in out
    assert "simulated motors received 0x80 (motor off): id 1, id 2" in out
    rows = read_log(log)
    assert any(r["state"] == "fade" for r in rows)
    assert rows[-1]["state"] == "off" and rows[-1]["cause"] == name


# ---- dry runs: 50 Hz ticks, torque follows the controller, within the limit ----
def make_policy(seed=0) -> ExoPolicy:
    rng = np.random.default_rng(seed)
    shapes = [(128, EXO_OBS_DIM), (64, 128), (2, 64)]
    weights = [(rng.normal(0, 1.0 / math.sqrt(i), (o, i)), rng.normal(0, 0.1, o)) for o, i in shapes]
    return ExoPolicy(weights, np.zeros(EXO_OBS_DIM), np.full(EXO_OBS_DIM, 0.25))


def _floats(rows, *cols):
    return np.array([[float(r[c]) for c in cols] for r in rows])


def test_dry_run_policy_ticks_at_50_hz_and_torque_follows_the_policy(tmp_path):
    policy = make_policy()
    policy.save(tmp_path / "exo_policy.npz")
    # a 4 N·m limit: even a jump of u from -1 to 1 (8 N·m) stays inside the 10 N·m-per-tick rate limit,
    # so the torque must be exactly the policy's output times the limit, quantised
    args = dry_args(tmp_path, controller="policy", policy=tmp_path / "exo_policy.npz", duration_s=2.0,
                    rate_limit_nm_per_s=500.0, kt_nm_per_a=2.5, limit_nm=4.0)
    result, frames, rows = run_dry(args)
    assert result.exit_code == 0 and result.loop.faults == []

    ticks = np.array([int(r["tick"]) for r in rows])
    assert np.array_equal(ticks, np.arange(len(rows)))
    periods = _floats(rows[1:], "period_ms")[:, 0]
    assert abs(np.median(periods) - 20.0) < 0.5
    t = _floats(rows, "t_s")[:, 0]
    lateness = t - np.round(t / d.CONTROL_DT_S) * d.CONTROL_DT_S
    assert np.median(np.abs(lateness)) < 1e-3  # ticks start on absolute 20 ms deadlines
    tau = _floats(rows, "tau_r_nm", "tau_l_nm")
    assert np.all(np.abs(tau) <= args.limit_nm)

    # Replay the logged hip states through the training observation and the policy.
    run = [r for r in rows if r["state"] in TORQUE_STATES]
    hist = ExoObsHistory()
    hip = _floats(run, "q_r_rad", "q_l_rad", "dq_r_rad_s", "dq_l_rad_s")
    hist.reset(*hip[0])
    u_replay = []
    for h in hip:
        hist.push_state(*h)
        u = policy(hist.observation())
        hist.push_action(*u)
        u_replay.append(u)
    u_log = _floats(run, "u_r", "u_l")
    assert np.allclose(u_log, u_replay, atol=2e-3)  # the log rounds q to 1e-6 rad, dq to 1e-5 rad/s
    assist = [i for i, r in enumerate(run) if r["state"] == "assist"]
    assert len(assist) > 50
    expected = np.trunc(u_log[assist] * args.limit_nm / 2.5 * 100) / 100 * 2.5
    assert np.allclose(tau[[int(run[i]["tick"]) for i in assist]], expected, atol=0.026)
    assert np.ptp(u_log[assist, 0]) > 0.2  # the policy really moved with the gait


def test_dry_run_dofc_torque_follows_the_delayed_feedback_law(tmp_path):
    args = dry_args(tmp_path, controller="dofc", dofc_kappa_nm=8.0, dofc_delay_s=0.2, duration_s=2.0,
                    rate_limit_nm_per_s=500.0)
    result, _, rows = run_dry(args)
    assert result.exit_code == 0
    run = [r for r in rows if r["state"] in TORQUE_STATES]
    q = _floats(run, "q_r_rad", "q_l_rad")
    y = np.sin(q[:, 0]) - np.sin(q[:, 1])
    n = round(args.dofc_delay_s / d.CONTROL_DT_S)
    u = _floats(run, "u_r", "u_l")
    expected = np.clip(8.0 * y[:-n] / args.limit_nm, -1, 1)
    assert np.allclose(u[n:, 0], expected, atol=1e-3) and np.allclose(u[n:, 1], -expected, atol=1e-3)
    assert np.all(u[:n] == 0)  # no output before a full delay has been seen
    tau = _floats(rows, "tau_r_nm", "tau_l_nm")
    assert np.all(np.abs(tau) <= args.limit_nm) and np.max(np.abs(tau)) > 2.0


def test_zero_controller_is_the_no_assist_condition(tmp_path):
    result, frames, rows = run_dry(dry_args(tmp_path, controller="zero", duration_s=0.5))
    assert result.exit_code == 0
    assert all(float(r["tau_r_nm"]) == 0 and float(r["tau_l_nm"]) == 0 for r in rows)
    a1 = [m for m in frames if m.arbitration_id in (0x141, 0x142) and m.data[0] == 0xA1]
    assert a1 and all(bytes(m.data) == x8.encode_torque(0.0) for m in a1)


def test_calibrate_prints_the_standing_zero(capsys):
    code = d.main(["--calibrate", "--dry-run", "--zero-s", "0.3", "--duration", "0.4", "--stale-ticks", "10"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    offsets = [float(x) for x in captured.out.split("--zero-offsets-deg ")[1].split(")")[0].split()]
    assert np.allclose(offsets, [123.45, -67.89], atol=0.5)  # the simulated motors' angles at hip zero
    assert "q_r" in captured.out and "motors off" in captured.out


# ---- a stalled host: the simulated wearer must not start walking while the loop still zeroes ----
def test_dry_run_stalled_while_zeroing_still_zeroes_arms_and_walks(monkeypatch, tmp_path):
    """The loop thread blocked for 1 s of wall time in the middle of the standing zero, as a loaded host that
    deschedules the process would: the zero lasts ticks, so the simulated wearer must still be standing."""
    add, calls = d.StandingZero.add, itertools.count()

    def stalled_add(self, samples):
        add(self, samples)
        if next(calls) == 5:  # 5 of the zero's 15 ticks done
            time.sleep(1.0)  # longer than the 0.5 s by which a wall-clock walk would follow the zero
    monkeypatch.setattr(d.StandingZero, "add", stalled_add)
    args = dry_args(tmp_path, controller="dofc", duration_s=1.4)
    result, _, rows = run_dry(args)
    assert result.exit_code == 0, result.message
    assert result.loop.faults == [] and result.loop.cause == "duration"
    zeroing = [r for r in rows if r["state"] == "zeroing"]
    assert len(zeroing) >= round(args.zero_s / d.CONTROL_DT_S) - 1  # the tick completing the zero is armed
    assert any(float(r["period_ms"]) > 900 for r in zeroing)  # the stall happened while zeroing
    assert np.all(np.abs(_floats(zeroing, "dq_r_rad_s", "dq_l_rad_s")) < math.radians(20.0))  # stood still
    armed = [r for r in rows if r["state"] in TORQUE_STATES]
    q = np.degrees(_floats(armed, "q_r_rad", "q_l_rad"))
    assert np.all(np.abs(q[0]) <= args.arm_angle_max_deg)  # standing at arming
    assert np.all(np.ptp(q, axis=0) > 15.0)  # and walking once armed: not a zero passed by never walking


def _sim_hip_deg(motors, sim):
    """Both hips' angle (deg) and speed (deg/s) as the simulated motors report them."""
    samples = motors.poll()
    assert all(s is not None for s in samples)
    return [(s.angle_counts / 100 - z, s.speed_dps) for s, z in zip(samples, sim.zero_deg)]


@pytest.mark.parametrize("walk_after", ["torque", "polls"])
def test_simulated_wearer_stands_until_armed_however_much_time_passes(walk_after):
    """On the simulation's own clock: hours may pass before the loop arms (first 0xA1) or before the
    calibration's zero has had its ticks; the wearer stands all along, then walks stand_s later."""
    sniffer = Sniffer()
    clock = StepClock()
    sim = exo_device.sim.SimulatedX8Motors(sniffer.channel, (1, 2), zero_deg=(10.0, 20.0), stand_s=0.5,
                                       walk_after=walk_after, walk_after_polls=4, clock=clock)
    bus = can.Bus(interface="virtual", channel=sniffer.channel)
    try:
        with sim, x8.MotorPair(bus, (1, 2), 0.2) as motors:
            motors.start(1000)
            for t in (0.0, 1.0, 60.0):  # three polls, however far apart
                clock.t = t
                assert all(abs(q) < 0.3 and abs(dq) < 3 for q, dq in _sim_hip_deg(motors, sim))
            assert sim.walk_from_s is None
            if walk_after == "torque":
                motors.command_current([0, 0])  # arming; zero current counts (the zero controller's)
                motors.poll()
            else:
                motors.poll()  # the 4th angle request
            start = clock.t
            assert sim.walk_from_s == pytest.approx(start + 0.5)
            clock.t = start + 0.5 + 2.25 / sim.stride_hz  # faded in (1 s), at a quarter stride: right hip at its peak
            (q_r, dq_r), (q_l, _) = _sim_hip_deg(motors, sim)
            assert q_r == pytest.approx(sim.mean_deg + sim.amplitude_deg, abs=0.3) and abs(dq_r) < 3
            assert q_l == pytest.approx(sim.mean_deg - sim.amplitude_deg, abs=0.3)
    finally:
        bus.shutdown()
        sniffer.frames()


def test_simulated_walk_trigger_is_checked():
    with pytest.raises(ValueError, match="walk_after"):
        exo_device.sim.SimulatedX8Motors("unused", walk_after="soon")
    with pytest.raises(ValueError, match="walk_after_polls"):
        exo_device.sim.SimulatedX8Motors("unused", walk_after="polls")


def test_the_dry_run_injects_what_the_command_line_offers():
    """--inject's choices (deploy_exo, which cannot import exo_device.sim at module level) are what FaultInjector
    does."""
    assert exo_device.sim.INJECTABLE_FAULTS == d.INJECTABLE_FAULTS
    assert set(exo_device.sim.SIM_FAULTS) < set(d.INJECTABLE_FAULTS)
