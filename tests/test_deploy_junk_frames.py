"""Frames that are not a well-formed motor reply are ignored, while polling and while switching off.

Anything on the bus can send them: ``cansend can0 241#R`` (a remote frame on a reply ID, which python-can gives
DLC 8 and no data), error frames, extended IDs, a wrong length, another device's ID. Each kind carries the
command byte the loop is waiting for where it has data, so taking it for a reply would show as well.
"""

import itertools
import os
import threading

import can
import pytest

import deploy_exo as d
import exo_device.operator as op
import exo_device.sim
import exo_device.x8_motors as x8
from test_deploy_faults import dry_args, read_log

_channels = itertools.count()


def junk(kind: str, motor_id: int, cmd: int) -> can.Message:
    """One frame of ``kind`` that looks like motor ``motor_id``'s reply to ``cmd`` but is not one."""
    rid, data = x8.reply_id(motor_id), bytes([cmd, 0x32, 0x64, 0, 0xF4, 0x01, 0x2D, 0])
    if kind == "remote":  # cansend can0 241#R
        return can.Message(arbitration_id=rid, is_remote_frame=True, dlc=8, is_extended_id=False)
    if kind == "remote_dlc0":
        return can.Message(arbitration_id=rid, is_remote_frame=True, dlc=0, is_extended_id=False)
    if kind == "error":
        return can.Message(arbitration_id=rid, is_error_frame=True, data=data, is_extended_id=False)
    if kind == "extended":
        return can.Message(arbitration_id=rid, data=data, is_extended_id=True)
    if kind == "short":  # DLC 7
        return can.Message(arbitration_id=rid, data=data[:7], is_extended_id=False)
    if kind == "dlc8_short_data":  # a DLC that promises 8 bytes over 4 (a driver or a tool that lies)
        return can.Message(arbitration_id=rid, data=data[:4], dlc=8, is_extended_id=False, check=False)
    if kind == "empty":
        return can.Message(arbitration_id=rid, data=b"", is_extended_id=False)
    if kind == "fd":
        return can.Message(arbitration_id=rid, data=data, is_fd=True, is_extended_id=False)
    if kind == "foreign_id":  # a third motor's reply
        return can.Message(arbitration_id=x8.reply_id(3), data=data, is_extended_id=False)
    raise ValueError(kind)


JUNK_KINDS = ("remote", "remote_dlc0", "error", "extended", "short", "dlc8_short_data", "empty", "fd", "foreign_id")


class JunkTalker:
    """On the loop's channel: answers every request of the loop with junk frames of ``kinds`` (sent while the
    loop waits for the real replies of the simulated motors), and can queue junk ahead of time."""

    def __init__(self, channel: str, kinds, motor_ids=(1, 2)):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.kinds, self.ids = kinds, motor_ids
        self.sent_after: dict[int, int] = {}  # request command byte -> junk frames sent in answer
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def burst(self, cmd: int) -> None:
        for mid in self.ids:
            for kind in self.kinds:
                self.bus.send(junk(kind, mid, cmd))

    def _run(self):
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.005)
            if msg is None or msg.arbitration_id not in [x8.request_id(m) for m in self.ids] or not msg.data:
                continue
            cmd = msg.data[0]
            if cmd in (x8.CMD_READ_ANGLE, x8.CMD_MOTOR_OFF):  # every tick's poll, and every switch-off
                self.burst(cmd)
                self.sent_after[cmd] = self.sent_after.get(cmd, 0) + len(self.ids) * len(self.kinds)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.bus.shutdown()


def _with_motors(kind, body):
    channel = f"junk-{os.getpid()}-{next(_channels)}"
    loop_bus = can.Bus(interface="virtual", channel=channel)  # no ID filter: every frame reaches _key
    try:
        with exo_device.sim.SimulatedX8Motors(channel, (1, 2)) as sim, JunkTalker(channel, [kind]) as talker:
            motors = x8.MotorPair(loop_bus, (1, 2), reply_timeout_s=0.2)  # returns once all replies are in
            motors.start(watchdog_ms=200)
            body(motors, sim, talker)
    finally:
        loop_bus.shutdown()


@pytest.mark.parametrize("kind", JUNK_KINDS)
def test_polling_ignores_junk(kind):
    def body(motors, sim, talker):
        for _ in range(3):
            talker.burst(x8.CMD_READ_ANGLE)  # queued before the poll: what the poll's drain meets
            samples = motors.poll()  # junk also answers its requests, racing the real replies
            assert all(s is not None for s in samples)
            assert [s.temp_c for s in samples] == [sim.temp_c] * 2  # the motors' replies, not the junk (0x32)
            motors.command_current([50, -50])
    _with_motors(kind, body)


@pytest.mark.parametrize("kind", JUNK_KINDS)
def test_switching_off_ignores_junk(kind):
    def body(motors, sim, talker):
        motors.command_current([50, -50])
        talker.burst(x8.CMD_MOTOR_OFF)  # queued ahead of the acknowledgements
        acks = motors.motors_off(wait_for_ack_s=0.2)  # junk also answers the 0x80 requests
        assert acks == [True, True] and motors.off_acknowledged == [True, True]
        assert not any(sim.enabled) and sorted(sim.off_received[-2:]) == [1, 2]
    _with_motors(kind, body)


def test_dry_run_with_junk_on_the_bus_runs_and_switches_off_cleanly(tmp_path, capsys):
    """The whole loop, every kind of junk answering every poll and every 0x80: assist, then a clean stop."""
    args = dry_args(tmp_path, controller="dofc", duration_s=0.8)
    channel = f"junk-run-{os.getpid()}-{next(_channels)}"
    with JunkTalker(channel, JUNK_KINDS) as talker:
        result = d.run_session(args, channel=channel, install_signals=False)
    assert result.exit_code == 0, result.message
    assert result.loop.faults == [] and result.loop.internal_error_traceback is None
    assert result.loop.state is op.LoopState.OFF and result.loop.cause == "duration"
    assert result.summary["off_acknowledged"] == {"right": True, "left": True}
    assert talker.sent_after[x8.CMD_READ_ANGLE] > 0 and talker.sent_after[x8.CMD_MOTOR_OFF] > 0
    rows = read_log(args.log)
    assert any(r["state"] == "assist" for r in rows) and rows[-1]["state"] == "off"
    assert "Traceback" not in capsys.readouterr().err


def test_a_junk_frame_is_never_taken_for_a_reply():
    motors = x8.MotorPair(None, (1, 2), reply_timeout_s=0.01)
    for kind in JUNK_KINDS:
        assert motors._key(junk(kind, 1, x8.CMD_READ_ANGLE)) is None, kind
    good = can.Message(arbitration_id=x8.reply_id(2), data=bytes([x8.CMD_READ_ANGLE] + [0] * 7), is_extended_id=False)
    assert motors._key(good) == (1, x8.CMD_READ_ANGLE)
