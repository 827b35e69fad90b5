"""What the operator sees and does around deploy_exo.py's loop: the arming dialogue (the dry run rehearses the
device's), a state line on every transition and a status line at most once a second, the hint to --dry-run
when there is no CAN bus, and python-can's PCAN timestamp warning kept off the terminal.

The state and status lines are checked on a simulated clock that drives both the real-time scheduler and the
loop, so their times are the test's and a stalled host cannot move a line into another second."""

import builtins
import importlib.util
import io
import logging
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import deploy_exo as d
import exo_device.operator as op
import exo_device.x8_motors as x8
from test_deploy_faults import dry_args, read_log, run_dry
from test_deploy_safety import FakeMotors, ScriptedController

ROOT = Path(d.__file__).resolve().parent
LINE = re.compile(r"^\s*(?P<t>\d+\.\d\d) s  (?P<what>FAULT|status \w+|\w+): (?P<detail>.*)$")


class SteppedClock:
    """The scheduler's and the loop's clock: time moves only when the scheduler sleeps or a tick works."""

    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t

    def sleep(self, seconds):
        self.t += seconds


def parse(text):
    """[(t_s, what, detail)] of the display's lines; every line must be one of them."""
    out = []
    for line in text.splitlines():
        m = LINE.match(line)
        assert m, f"not a display line: {line!r}"
        out.append((float(m["t"]), m["what"], m["detail"]))
    return out


def drive(loop, clock, ticks, *, work_s=0.001, stall_at=None, stall_s=0.0, stop_at=None):
    """Run ``loop`` under RealTimeLoop on ``clock`` for at most ``ticks`` ticks: each tick works ``work_s``
    (``stall_s`` more at tick ``stall_at``); ``stop_at``: the operator's Ctrl-C before that tick."""
    count = [0]

    def tick(period_s):
        k = count[0]
        count[0] += 1
        if k == stop_at:
            loop.request_stop("SIGINT")
        keep_going = loop.tick(period_s)
        clock.t += work_s + (stall_s if k == stall_at else 0.0)
        return keep_going and count[0] < ticks

    d.RealTimeLoop(d.CONTROL_DT_S, clock=clock, sleep=clock.sleep).run(tick)


def offline_loop(out, motors=None, clock=None, **settings):
    settings = dict(dict(zero_ticks=10, ramp_s=0.1, fade_s=0.1), **settings)
    motors = motors or FakeMotors()
    display = op.OperatorDisplay(out)  # outside `with`: lines are printed at once
    return d.DeployLoop(motors, ScriptedController([(0.5, -0.5)] * 10_000), d.TorqueShaper(10.0, 2.5, 150.0),
                        d.Calibration([0.0, 0.0], (1, -1), 2.5), d.LoopSettings(**settings), display=display,
                        clock=clock or SteppedClock())


# ---- state lines ----------------------------------------------------------------------------------------------
def test_every_transition_prints_one_state_line_in_order():
    out, clock = io.StringIO(), SteppedClock()
    loop = offline_loop(out, clock=clock)
    drive(loop, clock, 400, stop_at=150)
    assert loop.state is op.LoopState.OFF and loop.cause == "SIGINT"
    lines = parse(out.getvalue())
    states = [(t, what, detail) for t, what, detail in lines if not what.startswith("status")]
    assert [w for _, w, _ in states] == ["zeroing", "standing", "armed", "ramp", "assist", "fade", "off"]
    t = {w: t for t, w, _ in states}
    # zero_ticks 10: the 10th reading completes the zero, and that tick is the first armed one (t = 0.18 s)
    assert t["zeroing"] == 0.0 and t["standing"] == t["armed"] == t["ramp"] == pytest.approx(0.18)
    assert t["assist"] == pytest.approx(0.18 + 0.1 - 0.02)  # ramp_s 0.1: the gain reaches 1 on its 5th tick
    assert t["fade"] == pytest.approx(150 * 0.02)
    detail = {w: dt for _, w, dt in states}
    assert "motors off" in detail["zeroing"] and "checking the standing pose" in detail["standing"]
    assert "within +-10 deg" in detail["armed"]
    assert "soft-starts over 0.1 s, limit 10 N·m" in detail["ramp"]
    assert detail["fade"].startswith("stop (SIGINT)") and detail["off"].startswith("stopped (SIGINT)")


def test_fault_stall_and_operator_reset_lines():
    out, clock = io.StringIO(), SteppedClock()
    loop = offline_loop(out, clock=clock, zero_ticks=0, exit_on_fault=False)
    drive(loop, clock, 40, stall_at=20, stall_s=0.4)  # 0.4 s without a tick: longer than the motors' watchdog
    loop._latch(d.Fault("send_failed", "right motor (id 1): 0xA1 frame not sent"))
    drive(loop, clock, 3)
    loop.operator_reset()
    drive(loop, clock, 10)
    states = [(w, dt) for _, w, dt in parse(out.getvalue()) if not w.startswith("status")]
    names = [w for w, _ in states]
    assert names[:4] == ["armed", "ramp", "assist", "ramp"]  # no zero: armed at the first tick
    assert re.match(r"torque soft-starts .*\(stall 4\d\d ms > motor watchdog: soft start again\)", states[3][1])
    fault = names.index("FAULT")
    assert states[fault][1] == ("send_failed: right motor (id 1): 0xA1 frame not sent - torque zero, "
                                "both motors off (0x80)")
    assert names[fault + 1:fault + 3] == ["armed", "ramp"] and "re-armed by the operator" in states[fault + 2][1]
    assert names.count("FAULT") == 1  # latched ticks repeat no line


# ---- status lines -------------------------------------------------------------------------------------------
def test_status_at_most_once_a_second_with_torque_angle_speed_and_period_error():
    out, clock = io.StringIO(), SteppedClock()
    motors = FakeMotors()
    loop = offline_loop(out, motors=motors, clock=clock)
    # tick 120 works 30 ms longer (an overrun): the scheduler skips one 20 ms slot, so the 150th and last
    # tick starts at 3.00 s and prints the last status line
    drive(loop, clock, 150, stall_at=120, stall_s=0.03)
    status = [(t, w, dt) for t, w, dt in parse(out.getvalue()) if w.startswith("status")]
    assert [t for t, _, _ in status] == pytest.approx([1.0, 2.0, 3.0]) and loop.t_s == pytest.approx(3.0)
    assert all(b - a >= 1.0 - 1e-6 for a, b in zip([0.0] + [t for t, _, _ in status], [t for t, _, _ in status]))
    t, what, detail = status[-1]
    assert what == "status assist"
    # the last tick's numbers: torque 0.5 x 10 N·m (right), -0.5 x 10 (left) commanded; the fake motors report
    # 0 A (measured 0 N·m) and 10 deg/s, which the left side's sign -1 turns into -10 deg/s of hip speed
    assert detail.startswith("R/L torque +5.0/-5.0 N·m meas +0.0/-0.0 | ")
    angle = np.degrees(loop.hip[:2])
    assert f"| hip {angle[0]:+.1f}/{angle[1]:+.1f} deg +10/-10 deg/s |" in detail
    assert len(f"{t:8.2f} s  {what}: {detail}") <= 125  # one terminal line (the old layout took 166 columns)
    # the late tick (period 50 ms instead of 20 ms after the 30 ms stall; the scheduler skips the missed
    # slot) is in the third second's maximum only
    errors = [float(re.search(r"\| period error (\S+) ms$", dt)[1]) for _, _, dt in status]
    assert errors[0] == pytest.approx(0.0, abs=1e-6) and errors[1] == pytest.approx(0.0, abs=1e-6)
    assert errors[2] == pytest.approx(20.0, abs=0.01)


def test_status_while_zeroing_shows_no_angle_yet():
    out, clock = io.StringIO(), SteppedClock()
    loop = offline_loop(out, clock=clock, zero_ticks=60)  # 1.2 s of zero: the first status falls inside it
    drive(loop, clock, 55)
    status = [dt for _, w, dt in parse(out.getvalue()) if w == "status zeroing"]
    assert len(status) == 1 and "hip --/-- deg" in status[0] and "R/L torque +0.0/+0.0 N·m" in status[0]


def test_a_failing_display_never_stops_the_loop(capsys):
    class Broken(op.OperatorDisplay):
        def after_tick(self, loop):
            raise RuntimeError("terminal gone")

    motors = FakeMotors()
    loop = d.DeployLoop(motors, ScriptedController([(0.5, 0.5)] * 100), d.TorqueShaper(10.0, 2.5, 150.0),
                        d.Calibration([0.0, 0.0], (1, 1), 2.5), d.LoopSettings(zero_ticks=0, ramp_s=0.1),
                        display=Broken())
    for _ in range(20):
        assert loop.tick(0.02)
    assert loop.faults == [] and loop.state is op.LoopState.ASSIST and len(motors.commands) == 20
    err = capsys.readouterr().err
    assert err.count("operator display failed (RuntimeError: terminal gone)") == 1


# ---- the dry run: the device's dialogue, the same lines, logs as before ---------------------------------------
class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_dry_run_asks_the_operator_to_arm_like_the_device(tmp_path, monkeypatch):
    prompts = []
    monkeypatch.setattr(sys, "stdin", Terminal())
    monkeypatch.setattr(builtins, "input", lambda prompt="": prompts.append(prompt) or "arm")
    out = io.StringIO()
    args = dry_args(tmp_path, yes=False, duration_s=2.2)
    result = d.run_session(args, install_signals=False, out=out)
    assert result.exit_code == 0, result.message
    assert len(prompts) == 1 and "Type 'arm'" in prompts[0]
    text = out.getvalue()
    assert "Dry run: simulated motors and a scripted wearer" in text
    assert "Before arming: e-stop in reach" in text and "Limit 10 N·m per hip, controller dofc." in text
    display = [ln for ln in text.splitlines() if LINE.match(ln)]
    states = [w for _, w, _ in parse("\n".join(display)) if not w.startswith("status")]
    # the order of the transitions; a loaded host may add a "ramp" line (a stall restarts the soft start)
    firsts = [w for i, w in enumerate(states) if w not in states[:i]]
    assert firsts == ["zeroing", "standing", "armed", "ramp", "assist", "fade", "off"]
    status_t = [t for t, w, _ in parse("\n".join(display)) if w.startswith("status")]
    assert status_t and all(b - a >= 1.0 - 1e-6 for a, b in zip([0.0] + status_t, status_t))
    # the log is as before: its columns, one row per tick, the display wrote nothing into it
    rows = read_log(args.log)
    assert list(rows[0]) == [name for name, _, _ in d.LOG_COLUMNS]
    assert [int(r["tick"]) for r in rows] == list(range(result.summary["ticks"]))
    assert {r["source"] for r in rows} == {"dry-run"}


@pytest.mark.parametrize("answer", ["no", ""])
def test_dry_run_not_armed_sends_no_torque(tmp_path, monkeypatch, answer):
    monkeypatch.setattr(sys, "stdin", Terminal())
    monkeypatch.setattr(builtins, "input", lambda prompt="": answer)
    result = d.run_session(dry_args(tmp_path, yes=False), install_signals=False, out=io.StringIO())
    assert result.exit_code == 2 and result.message == "not armed: the operator did not confirm"
    assert result.sim.torque_commands == [0, 0] and set(result.sim.off_received) == {1, 2}


def test_dry_run_without_a_terminal_needs_yes(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sys, "stdin", io.StringIO())  # not a terminal (a pipe, a CI job)
    code = d.main(["--dry-run", "--limit", "5", "--controller", "zero", "--duration", "0.5"])
    err = capsys.readouterr().err
    assert code == 2 and "no operator terminal to confirm arming: run from a terminal, or pass --yes" in err


def test_the_dry_run_log_says_where_its_numbers_come_from(tmp_path):
    result, _, rows = run_dry(dry_args(tmp_path, duration_s=0.5))
    assert result.exit_code == 0 and rows and all(r["source"] == "dry-run" for r in rows)


# ---- no bus: the hint; PCAN: no timestamp warning -------------------------------------------------------------
def test_no_can_interface_points_to_the_dry_run(capsys):
    code = d.main(["--limit", "5", "--controller", "zero", "--channel", "smat-test-no-such-can9", "--yes"])
    err = capsys.readouterr().err
    assert code == 2 and "cannot open socketcan channel smat-test-no-such-can9" in err
    assert "without the device, --dry-run runs the same loop on simulated motors" in err
    assert len(err.strip().splitlines()) == 1


def test_pcan_uptime_warning_is_dropped_and_nothing_else():
    if importlib.util.find_spec("uptime") is not None:
        pytest.skip("the uptime package is installed here: python-can has no warning to drop")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, str(ROOT / "deploy_exo.py"), "--limit", "5", "--controller", "zero",
                           "--interface", "pcan", "--yes"], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "cannot open pcan channel can0" in proc.stderr
    assert "uptime" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    # the filter drops that one message; other warnings of python-can's PCAN backend still come through
    keep = x8.NotPcanUptimeWarning()
    record = lambda msg: logging.LogRecord("can.pcan", logging.WARNING, __file__, 1, msg, None, None)  # noqa: E731
    assert not keep.filter(record("uptime library not available, timestamps are relative to boot time"))
    assert keep.filter(record("PCAN channel is busy"))
