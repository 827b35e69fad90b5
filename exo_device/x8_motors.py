"""The actuator layer: two MyActuator X8-25 on one CAN bus, in their CAN protocol as SPEC.md section 8 measures
it (MyActuator "Servo Motor Control Protocol" V3 / V4.2).

* The codec: CAN 2.0 at 1 Mbit/s, standard 11-bit IDs, request 0x140 + id, reply 0x240 + id, DLC 8,
  little-endian. ``encode_*`` builds what the host sends (0xA1 torque current, the 0x92 / 0x9A / 0x9C reads,
  0x80 motor off, 0xB3 comm watchdog), ``decode_*`` reads the motors' replies (``MotorState``, ``MotorStatus``,
  the multi-turn angle). The frame layouts (``FRAME_*``) are also the simulated motors' (``exo_device/sim.py``).
* ``MotorPair``: the right and left motor on one bus. ``start`` (motor off, comm watchdog, status), ``poll`` (one
  tick's readings, a ``MotorSample`` per motor), ``command_current`` (0xA1 to both) and ``motors_off`` (0x80 to
  both, also on leaving its ``with`` block); a frame that cannot be sent raises ``SendFailed``, a motor that
  does not answer at ``start`` ``SetupError`` (the device program's set-up error, defined here for that).

``deploy_exo.py`` (the device program) and ``exo_device/sim.py`` (the dry run's simulated motors) import it. It needs
python-can only and imports nothing of the project.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from dataclasses import dataclass
from typing import Optional, Sequence

import can

SIDES = ("right", "left")  # index 0 = right, 1 = left, as in the observation (q_r before q_l)


# --------------------------------------------------------------------------------------------------
# MyActuator X8-25 CAN protocol (V3 / V4.2): CAN 2.0, 1 Mbit/s, standard 11-bit IDs, DLC 8, little-endian
# --------------------------------------------------------------------------------------------------
REQUEST_BASE_ID = 0x140  # request to motor n: 0x140 + n
REPLY_BASE_ID = 0x240  # its reply: 0x240 + n
CMD_MOTOR_OFF = 0x80  # freewheel, back-drivable: the e-stop
CMD_READ_ANGLE = 0x92  # multi-turn output angle, int32 0.01 deg at bytes 4-7
CMD_READ_STATUS1 = 0x9A  # temperature, voltage (uint16 0.1 V), error flags (uint16)
CMD_READ_STATUS2 = 0x9C  # temperature, iq, speed, angle (same layout as the 0xA1 reply)
CMD_TORQUE = 0xA1  # torque closed loop: int16 iq in 0.01 A at bytes 4-5
CMD_SET_WATCHDOG = 0xB3  # the motor's CAN communication watchdog, uint32 ms at bytes 4-7 (0 = off)
IQ_COUNTS_PER_A = 100  # iq unit 0.01 A
ANGLE_COUNTS_PER_DEG = 100  # 0x92 unit 0.01 deg
INT16_MAX = 32767
MOTOR_ID_RANGE = (1, 32)  # MyActuator motor IDs
X8_25_KT_RANGE_NM_PER_A = (1.9, 3.1)  # what public sources give at the output (gear ratio 9:1)
ERROR_FLAGS = {
    0x0002: "stall", 0x0004: "low voltage", 0x0008: "over-voltage", 0x0010: "over-current",
    0x0040: "power overrun", 0x0100: "overspeed", 0x1000: "over-temperature",
}
POLL_COMMANDS = (CMD_READ_ANGLE, CMD_READ_STATUS2, CMD_READ_STATUS1)  # what one tick reads from each motor

FRAME_TORQUE = struct.Struct("<B3xh2x")  # 0xA1 request
FRAME_STATE = struct.Struct("<Bbhhh")  # 0xA1 / 0x9C reply: temp int8, iq int16, speed int16, angle int16
FRAME_ANGLE = struct.Struct("<B3xi")  # 0x92 reply
FRAME_STATUS1 = struct.Struct("<Bb2xHH")  # 0x9A reply
FRAME_U32 = struct.Struct("<B3xI")  # 0xB3 request and its echo


def request_id(motor_id: int) -> int:
    return REQUEST_BASE_ID + motor_id


def reply_id(motor_id: int) -> int:
    return REPLY_BASE_ID + motor_id


def encode_torque_counts(iq_counts: int) -> bytes:
    """0xA1 frame commanding ``iq_counts`` x 0.01 A."""
    if not -INT16_MAX <= iq_counts <= INT16_MAX:
        raise ValueError(f"torque current {iq_counts} x 0.01 A does not fit the frame's int16")
    return FRAME_TORQUE.pack(CMD_TORQUE, int(iq_counts))


def encode_torque(iq_a: float) -> bytes:
    """0xA1 frame commanding ``iq_a`` amperes (rounded to 0.01 A)."""
    if not math.isfinite(iq_a):
        raise ValueError(f"torque current {iq_a} A is not a finite number")
    return encode_torque_counts(round(iq_a * IQ_COUNTS_PER_A))


def encode_read(cmd: int) -> bytes:
    """A read request (0x92, 0x9A, 0x9C): the command byte and seven zeros."""
    if cmd not in (CMD_READ_ANGLE, CMD_READ_STATUS1, CMD_READ_STATUS2):
        raise ValueError(f"0x{cmd:02X} is not a read command")
    return bytes([cmd]) + bytes(7)


def encode_motor_off() -> bytes:
    return bytes([CMD_MOTOR_OFF]) + bytes(7)


def encode_set_watchdog(timeout_ms: int) -> bytes:
    """0xB3: the motor stops its output when no CAN command arrives for ``timeout_ms`` (0 disables)."""
    if not 0 <= timeout_ms <= 0xFFFFFFFF:
        raise ValueError(f"watchdog {timeout_ms} ms does not fit uint32")
    return FRAME_U32.pack(CMD_SET_WATCHDOG, int(timeout_ms))


@dataclass(frozen=True)
class MotorState:
    """The 0xA1 / 0x9C reply: temperature (deg C), torque current (A), output speed (deg/s), angle (deg)."""

    temp_c: int
    iq_a: float
    speed_dps: int
    angle_deg: int  # 1 deg: too coarse for the policy, hence 0x92


@dataclass(frozen=True)
class MotorStatus:
    """The 0x9A reply: temperature (deg C), bus voltage (V), error flags."""

    temp_c: int
    voltage_v: float
    error_flags: int


def _check_frame(data: bytes, cmd: int) -> None:
    if len(data) != 8 or data[0] != cmd:
        raise ValueError(f"not a 0x{cmd:02X} reply: {bytes(data).hex(' ')}")


def decode_motor_state(data: bytes) -> MotorState:
    """Decode a 0xA1 or 0x9C reply."""
    if len(data) != 8 or data[0] not in (CMD_TORQUE, CMD_READ_STATUS2):
        raise ValueError(f"not a 0xA1/0x9C reply: {bytes(data).hex(' ')}")
    _, temp, iq, speed, angle = FRAME_STATE.unpack(bytes(data))
    return MotorState(temp, iq / IQ_COUNTS_PER_A, speed, angle)


def decode_angle_counts(data: bytes) -> int:
    """Decode a 0x92 reply to the multi-turn output angle in 0.01 deg counts (exact, for the frozen check)."""
    _check_frame(data, CMD_READ_ANGLE)
    return FRAME_ANGLE.unpack(bytes(data))[1]


def decode_multi_turn_angle(data: bytes) -> float:
    """Decode a 0x92 reply to degrees."""
    return decode_angle_counts(data) / ANGLE_COUNTS_PER_DEG


def decode_status1(data: bytes) -> MotorStatus:
    """Decode a 0x9A reply."""
    _check_frame(data, CMD_READ_STATUS1)
    _, temp, voltage, flags = FRAME_STATUS1.unpack(bytes(data))
    return MotorStatus(temp, voltage / 10.0, flags)


def decode_watchdog_echo(data: bytes) -> int:
    """Decode the 0xB3 echo to the timeout (ms) the motor accepted."""
    _check_frame(data, CMD_SET_WATCHDOG)
    return FRAME_U32.unpack(bytes(data))[1]


def describe_error_flags(flags: int) -> str:
    names = [name for bit, name in ERROR_FLAGS.items() if flags & bit]
    unknown = flags & ~sum(ERROR_FLAGS)
    if unknown:
        names.append(f"unknown bits 0x{unknown:04X}")
    return ", ".join(names) if names else "none"



# --------------------------------------------------------------------------------------------------
# The two motors on one bus
# --------------------------------------------------------------------------------------------------
SEND_TIMEOUT_S = 0.005  # a send that cannot leave within 5 ms (full TX queue, bus-off) is a failed send


class SendFailed(Exception):
    """A frame could not be put on the bus."""


class SetupError(Exception):
    """The device is not ready to run (bus, motors, policy file); the message says what to do."""


@dataclass
class MotorSample:
    """One tick's readings from one motor (all three poll replies arrived)."""

    angle_counts: int  # multi-turn output angle, 0.01 deg
    speed_dps: int  # output speed, deg/s
    iq_a: float  # measured torque current, A
    temp_c: int
    voltage_v: float
    error_flags: int


class MotorPair:
    """The right and left X8-25 on one CAN bus. Leaving the ``with`` block always sends 0x80 to both."""

    def __init__(self, bus: can.BusABC, motor_ids: tuple[int, int], reply_timeout_s: float) -> None:
        self.bus = bus
        self.ids = tuple(motor_ids)
        self.reply_timeout_s = reply_timeout_s
        self._side_of_reply = {reply_id(mid): i for i, mid in enumerate(self.ids)}
        self.last_torque_reply: list[Optional[MotorState]] = [None, None]
        self.off_acknowledged = [False, False]
        self.read_errors = 0

    def __enter__(self) -> "MotorPair":
        return self

    def __exit__(self, *exc) -> None:
        self.motors_off()

    def _send(self, side: int, data: bytes) -> None:
        msg = can.Message(arbitration_id=request_id(self.ids[side]), data=data, is_extended_id=False)
        try:
            self.bus.send(msg, timeout=SEND_TIMEOUT_S)
        except can.CanError as exc:
            raise SendFailed(f"{describe_motor(side, self.ids)}: 0x{data[0]:02X} frame not sent "
                             f"({type(exc).__name__}: {exc})") from None

    def _replies(self, wanted: set[tuple[int, int]], timeout_s: float) -> dict[tuple[int, int], bytes]:
        """Collect replies keyed (side, command byte) until all ``wanted`` arrived or the timeout passed."""
        got: dict[tuple[int, int], bytes] = {}
        deadline = time.perf_counter() + timeout_s
        while True:
            remaining = deadline - time.perf_counter()
            if remaining <= 0:  # checked on every pass: a babbling bus must not stretch the tick
                return got
            try:
                msg = self.bus.recv(timeout=remaining)
            except can.CanError:  # a read error counts as missing replies (stale after a few ticks)
                self.read_errors += 1
                return got
            if msg is None:
                continue
            key = self._key(msg)
            if key is None:
                continue
            if key[1] == CMD_TORQUE:  # the previous tick's 0xA1 echo: keep its current for the log
                self.last_torque_reply[key[0]] = decode_motor_state(msg.data)
            if key in wanted:
                got[key] = bytes(msg.data)
                if wanted.issubset(got):
                    return got

    def _key(self, msg: can.Message) -> Optional[tuple[int, int]]:
        """(side, command byte) of a well-formed reply; None for anything else, which is then ignored.

        A reply is a classic data frame with a standard ID of one of our motors and 8 data bytes. Anything on
        the bus may send other frames: a remote frame (RTR, e.g. ``cansend can0 241#R``) has a DLC but no data,
        an error frame or an FD frame is no reply, so ``dlc`` alone is not trusted: the data must be there.
        """
        if (msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame or msg.is_fd or msg.dlc != 8
                or len(msg.data) != 8):
            return None
        side = self._side_of_reply.get(msg.arbitration_id)
        return None if side is None else (side, msg.data[0])

    def _drain(self) -> None:
        """Drop late replies to an earlier poll so they cannot pass for this tick's."""
        while True:
            try:
                msg = self.bus.recv(timeout=0.0)
            except can.CanError:
                self.read_errors += 1
                return
            if msg is None:
                return
            key = self._key(msg)
            if key is not None and key[1] == CMD_TORQUE:
                self.last_torque_reply[key[0]] = decode_motor_state(msg.data)

    def start(self, watchdog_ms: int) -> list[MotorStatus]:
        """Switch both off (known state), set the comm watchdog, read their status. Raises SetupError."""
        for side in (0, 1):
            self._send(side, encode_motor_off())
        self._replies({(s, CMD_MOTOR_OFF) for s in (0, 1)}, 0.05)
        for side in (0, 1):
            self._send(side, encode_set_watchdog(watchdog_ms))
        echoes = self._replies({(s, CMD_SET_WATCHDOG) for s in (0, 1)}, 0.1)
        for side in (0, 1):
            if (side, CMD_SET_WATCHDOG) not in echoes:
                raise SetupError(f"{describe_motor(side, self.ids)} did not answer 0xB3: check its power, the CAN "
                                 "wiring and 120 Ohm termination, the motor ID and the bus bitrate (1 Mbit/s)")
            accepted = decode_watchdog_echo(echoes[(side, CMD_SET_WATCHDOG)])
            if accepted != watchdog_ms:
                raise SetupError(f"{describe_motor(side, self.ids)} set its watchdog to {accepted} ms, not "
                                 f"{watchdog_ms} ms")
        for side in (0, 1):
            self._send(side, encode_read(CMD_READ_STATUS1))
        status = self._replies({(s, CMD_READ_STATUS1) for s in (0, 1)}, 0.1)
        if len(status) != 2:
            raise SetupError("a motor did not answer its status request (0x9A)")
        return [decode_status1(status[(s, CMD_READ_STATUS1)]) for s in (0, 1)]

    def poll(self) -> list[Optional[MotorSample]]:
        """Request angle, state and status from both motors; None for a motor whose replies did not all come."""
        self._drain()
        for side in (0, 1):
            for cmd in POLL_COMMANDS:
                self._send(side, encode_read(cmd))
        got = self._replies({(s, c) for s in (0, 1) for c in POLL_COMMANDS}, self.reply_timeout_s)
        samples: list[Optional[MotorSample]] = []
        for side in (0, 1):
            if not all((side, c) in got for c in POLL_COMMANDS):
                samples.append(None)
                continue
            state = decode_motor_state(got[(side, CMD_READ_STATUS2)])
            status = decode_status1(got[(side, CMD_READ_STATUS1)])
            samples.append(MotorSample(decode_angle_counts(got[(side, CMD_READ_ANGLE)]), state.speed_dps,
                                       state.iq_a, status.temp_c, status.voltage_v, status.error_flags))
        return samples

    def command_current(self, iq_counts: Sequence[int]) -> None:
        """Send 0xA1 to both motors (counts of 0.01 A, motor frame). Raises SendFailed."""
        for side in (0, 1):
            self._send(side, encode_torque_counts(int(iq_counts[side])))

    def motors_off(self, wait_for_ack_s: float = 0.005) -> list[bool]:
        """0x80 to both motors; never raises. Returns which ones acknowledged. Safe to call repeatedly."""
        for side in (0, 1):
            try:
                self._send(side, encode_motor_off())
            except SendFailed:
                pass  # the other motor still gets its 0x80; the motor's own watchdog cuts this one
        try:
            acks = self._replies({(s, CMD_MOTOR_OFF) for s in (0, 1)}, wait_for_ack_s)
        except Exception:  # a broken bus must not stop the shutdown path
            acks = {}
        self.off_acknowledged = [(s, CMD_MOTOR_OFF) in acks for s in (0, 1)]
        return list(self.off_acknowledged)


def describe_motor(side: int, motor_ids: Sequence[int]) -> str:
    return f"{SIDES[side]} motor (id {motor_ids[side]})"


class NotPcanUptimeWarning(logging.Filter):
    """Drops python-can's import-time PCAN warning that, without the optional ``uptime`` package, frame
    timestamps count from boot rather than from the epoch. This program never reads frame timestamps (it times
    replies on its own clock), so the warning says nothing about this run and only alarms the operator."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "uptime library not available" not in record.getMessage()


def quiet_pcan_uptime_warning() -> None:
    logger = logging.getLogger("can.pcan")
    if not any(isinstance(f, NotPcanUptimeWarning) for f in logger.filters):
        logger.addFilter(NotPcanUptimeWarning())
