"""MyActuator X8-25 codec (SPEC §8 worked frames) and how MotorPair puts frames on the bus."""

import itertools

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

import exo_device.sim
import exo_device.x8_motors as x8

_channels = itertools.count()


def frame(hexstr: str) -> bytes:
    return bytes.fromhex(hexstr)


# ---- the worked frames of SPEC §8 ----
def test_torque_command_worked_frame():
    assert x8.encode_torque(1.00) == frame("A1 00 00 00 64 00 00 00")


def test_torque_reply_worked_frame():
    s = x8.decode_motor_state(frame("A1 32 64 00 F4 01 2D 00"))
    assert (s.temp_c, s.iq_a, s.speed_dps, s.angle_deg) == (50, 1.00, 500, 45)


def test_multi_turn_angle_worked_frame():
    assert x8.decode_multi_turn_angle(frame("92 00 00 00 A0 8C 00 00")) == 360.00
    assert x8.decode_angle_counts(frame("92 00 00 00 A0 8C 00 00")) == 36000


def test_status1_worked_frame():
    s = x8.decode_status1(frame("9A 32 00 01 E5 01 04 00"))
    assert (s.temp_c, s.voltage_v, s.error_flags) == (50, 48.5, 0x0004)
    assert x8.describe_error_flags(s.error_flags) == "low voltage"


# ---- the other frames ----
def test_negative_values_are_twos_complement():
    assert x8.encode_torque(-1.00) == frame("A1 00 00 00 9C FF 00 00")
    s = x8.decode_motor_state(frame("9C F6 9C FF 0C FE D3 FF"))  # 0x9C shares the 0xA1 reply layout
    assert (s.temp_c, s.iq_a, s.speed_dps, s.angle_deg) == (-10, -1.00, -500, -45)
    assert x8.decode_multi_turn_angle(frame("92 00 00 00 60 73 FF FF")) == -360.00


def test_motor_off_read_and_watchdog_frames():
    assert x8.encode_motor_off() == frame("80 00 00 00 00 00 00 00")
    assert x8.encode_read(x8.CMD_READ_ANGLE) == frame("92 00 00 00 00 00 00 00")
    assert x8.encode_read(x8.CMD_READ_STATUS1) == frame("9A 00 00 00 00 00 00 00")
    assert x8.encode_read(x8.CMD_READ_STATUS2) == frame("9C 00 00 00 00 00 00 00")
    assert x8.encode_set_watchdog(100) == frame("B3 00 00 00 64 00 00 00")
    assert x8.decode_watchdog_echo(frame("B3 00 00 00 E8 03 00 00")) == 1000


def test_ids():
    assert x8.request_id(1) == 0x141 and x8.reply_id(1) == 0x241
    assert x8.request_id(2) == 0x142 and x8.reply_id(2) == 0x242


def test_error_flags_all_named():
    assert x8.describe_error_flags(0) == "none"
    assert x8.describe_error_flags(0x1012) == "stall, over-current, over-temperature"
    assert "unknown bits 0x0001" in x8.describe_error_flags(0x0001)


@given(st.integers(-x8.INT16_MAX, x8.INT16_MAX))
def test_torque_counts_round_trip(counts):
    data = x8.encode_torque_counts(counts)
    assert len(data) == 8 and data[0] == 0xA1 and data[1:4] == bytes(3) and data[6:] == bytes(2)
    assert int.from_bytes(data[4:6], "little", signed=True) == counts
    assert x8.encode_torque(counts / 100) == data


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), 400.0, -400.0])
def test_torque_encoder_refuses_unrepresentable(bad):
    with pytest.raises(ValueError):
        x8.encode_torque(bad)


@pytest.mark.parametrize("decoder, data", [
    (x8.decode_motor_state, "92 32 64 00 F4 01 2D 00"),  # wrong command byte
    (x8.decode_motor_state, "A1 32 64 00 F4 01 2D"),  # DLC 7
    (x8.decode_multi_turn_angle, "9A 00 00 00 A0 8C 00 00"),
    (x8.decode_status1, "9C 32 00 01 E5 01 04 00"),
    (x8.decode_watchdog_echo, "80 00 00 00 00 00 00 00"),
])
def test_decoders_refuse_other_frames(decoder, data):
    with pytest.raises(ValueError):
        decoder(frame(data))


def test_read_encoder_refuses_non_read_commands():
    with pytest.raises(ValueError):
        x8.encode_read(0xA1)


# ---- on the bus: standard IDs, replies matched on (id, DATA[0]) ----
def _bus_pair():
    ch = f"codec-test-{next(_channels)}"
    return can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch), ch


def test_frames_use_standard_ids_and_dlc_8():
    loop_bus, sniffer, ch = _bus_pair()
    with exo_device.sim.SimulatedX8Motors(ch, (1, 2)) as sim:
        motors = x8.MotorPair(loop_bus, (1, 2), reply_timeout_s=0.2)  # returns as soon as all replies are in
        motors.start(watchdog_ms=100)
        samples = motors.poll()
        motors.command_current([100, -100])
        motors.motors_off()
        assert all(s is not None for s in samples)
    frames = []
    while (m := sniffer.recv(timeout=0.0)) is not None:
        frames.append(m)
    sent = [m for m in frames if m.arbitration_id in (0x141, 0x142)]
    replies = [m for m in frames if m.arbitration_id in (0x241, 0x242)]
    assert sent and replies
    assert all(not m.is_extended_id and m.dlc == 8 for m in frames)
    assert {m.data[0] for m in sent} == {0x80, 0xB3, 0x9A, 0x92, 0x9C, 0xA1}
    a1 = {m.arbitration_id: bytes(m.data) for m in sent if m.data[0] == 0xA1}
    assert a1 == {0x141: x8.encode_torque(1.0), 0x142: x8.encode_torque(-1.0)}
    assert sim.watchdog_ms == [100, 100]
    loop_bus.shutdown()
    sniffer.shutdown()


def test_replies_matched_on_id_and_command_byte():
    """A frame with the right ID but another command byte, an extended ID, or another motor's ID is not
    taken for the reply that was asked for."""
    loop_bus, motor_bus, _ = _bus_pair()
    motors = x8.MotorPair(loop_bus, (1, 2), reply_timeout_s=0.02)
    angle = frame("92 00 00 00 A0 8C 00 00")
    motor_bus.send(can.Message(arbitration_id=0x241, data=frame("9A 32 00 00 E5 01 00 00"), is_extended_id=False))
    motor_bus.send(can.Message(arbitration_id=0x241, data=angle, is_extended_id=True))
    motor_bus.send(can.Message(arbitration_id=0x243, data=angle, is_extended_id=False))
    got = motors._replies({(0, x8.CMD_READ_ANGLE)}, 0.02)
    assert got == {}
    motor_bus.send(can.Message(arbitration_id=0x241, data=angle, is_extended_id=False))
    assert motors._replies({(0, x8.CMD_READ_ANGLE)}, 0.05) == {(0, x8.CMD_READ_ANGLE): angle}
    loop_bus.shutdown()
    motor_bus.shutdown()


def test_silent_motor_gives_a_clear_setup_error():
    loop_bus, other, _ = _bus_pair()
    motors = x8.MotorPair(loop_bus, (1, 2), reply_timeout_s=0.01)
    with pytest.raises(x8.SetupError, match=r"right motor \(id 1\) did not answer 0xB3"):
        motors.start(watchdog_ms=100)
    loop_bus.shutdown()
    other.shutdown()
