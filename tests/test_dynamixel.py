"""Protocol 2.0 codec, the emulated Dynamixel bus, and the LEAP hand driver running against it."""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable, Iterator

import dynamixel_sdk as dxl
import numpy as np
import pytest

from retarget.convention import Q_MAX, Q_MIN
from retarget.errors import ConfigError, InvalidInputError
from teleop.dynamixel import EmulatedDynamixelBus, LeapHandConfig, LeapHandDriver
from teleop.dynamixel import control_table as ct
from teleop.dynamixel.leap_hand import SIDE_JOINTS
from teleop.dynamixel.protocol import (
    BROADCAST_ID,
    CRC_TABLE,
    CorruptPacket,
    Instruction,
    Packet,
    PacketDecodeError,
    PacketReader,
    StatusError,
    crc16,
    decode_packet,
    encode_packet,
    encode_status,
    stuff,
    unstuff,
)
from teleop.errors import DeviceConnectionError, DeviceTimeoutError, NotConnectedError, ProtocolError

# Known packets from the ROBOTIS e-manual (Protocol 2.0 examples).
EMANUAL_PACKETS = [
    ("FF FF FD 00 01 03 00 01 19 4E", Packet(1, Instruction.PING, b"")),  # ping ID 1
    ("FF FF FD 00 01 07 00 55 00 06 04 26 65 5D", Packet(1, 0x55, bytes([0, 0x06, 0x04, 0x26]))),  # its status
    ("FF FF FD 00 01 07 00 02 84 00 04 00 1D 15", Packet(1, Instruction.READ, bytes([0x84, 0, 4, 0]))),
    ("FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0", Packet(1, 0x55, bytes([0, 0xA6, 0, 0, 0]))),
    ("FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89", Packet(1, Instruction.WRITE, bytes([0x74, 0, 0, 2, 0, 0]))),
]


def config(port: str, **kw: object) -> LeapHandConfig:
    """The LEAP defaults on the emulator's port. (The SDK's packet timeout, ~34 ms with the default 16 ms
    latency timer, leaves the emulator thread ample time even on a loaded machine.)"""
    return LeapHandConfig(port=port, **kw)  # type: ignore[arg-type]


def wait_for(predicate: Callable[[], bool], timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.002)
    return True


@pytest.fixture
def bus() -> Iterator[EmulatedDynamixelBus]:
    with EmulatedDynamixelBus() as b:
        yield b
        assert b.instruction_counts["HANDLER_ERROR"] == 0  # the emulator never choked on a packet


@pytest.fixture
def hand(bus: EmulatedDynamixelBus) -> Iterator[LeapHandDriver]:
    with LeapHandDriver(config(bus.port)) as h:
        yield h


# ---------------------------------------------------------------------------- codec


@pytest.mark.parametrize(("hex_packet", "packet"), EMANUAL_PACKETS)
def test_emanual_packets(hex_packet: str, packet: Packet) -> None:
    raw = bytes.fromhex(hex_packet)
    assert crc16(raw[:-2]) == raw[-2] | raw[-1] << 8
    assert decode_packet(raw) == packet
    assert encode_packet(packet.id, packet.instruction, packet.params) == raw


def test_crc_table_and_sdk_agree() -> None:
    assert CRC_TABLE[:8] == (0x0000, 0x8005, 0x800F, 0x000A, 0x801B, 0x001E, 0x0014, 0x8011)
    assert CRC_TABLE[-1] == 0x0202
    ph = dxl.PacketHandler(2.0)
    rng = random.Random(0)
    for n in (1, 7, 64, 300):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert crc16(data) == ph.updateCRC(0, list(data), n)
    assert crc16(b"23456789", crc16(b"1")) == crc16(b"123456789") == 0xFEE8  # CRC-16/BUYPASS check value


def test_stuffing_round_trip() -> None:
    pattern = b"\xff\xff\xfd"
    assert stuff(pattern) == b"\xff\xff\xfd\xfd"
    assert stuff(b"\xff\xff\xfd\xfd") == b"\xff\xff\xfd\xfd\xfd"
    rng = random.Random(1)
    for _ in range(300):
        pieces = [rng.choice([pattern, b"\xff", b"\xfd", b"\xff\xff", bytes([rng.randrange(256)])]) for _ in range(12)]
        field = b"".join(pieces)
        stuffed = stuff(field)
        at = stuffed.find(pattern)
        while at >= 0:  # every FF FF FD is followed by the stuffing FD, so it cannot be read as a header
            assert stuffed[at + 3 : at + 4] == b"\xfd"
            at = stuffed.find(pattern, at + 1)
        assert unstuff(stuffed) == field
    # a whole packet: LEN counts the stuffed bytes, the CRC covers them, and the SDK stuffs the same way
    params = bytes([0x74, 0x00]) + pattern + b"\x01"
    raw = encode_packet(1, Instruction.WRITE, params)
    assert raw[5] == 1 + len(params) + 1 + 2
    assert decode_packet(raw) == Packet(1, Instruction.WRITE, params)
    sdk = [0xFF, 0xFF, 0xFD, 0x00, 1, len(params) + 3, 0, Instruction.WRITE, *params, 0, 0]
    sdk = dxl.PacketHandler(2.0).addStuffing(sdk)
    assert bytes(sdk[:-2]) == raw[:-2]


def test_decode_errors_and_stream_reader() -> None:
    ping = encode_packet(1, Instruction.PING)
    with pytest.raises(PacketDecodeError, match="CRC mismatch"):
        decode_packet(ping[:-1] + b"\x00")
    with pytest.raises(PacketDecodeError, match="header"):
        decode_packet(b"\x00" + ping[1:])
    with pytest.raises(PacketDecodeError, match="LEN"):
        decode_packet(ping + b"\x00")
    status = encode_status(3, 0x80 | StatusError.ACCESS, b"\x01\x02")
    bad = status[:-1] + bytes([status[-1] ^ 1])
    stream = b"\x00\xff\x17" + ping + bad + status
    reader = PacketReader()
    out: list[Packet | CorruptPacket] = []
    for k in range(0, len(stream), 5):  # arrives in fragments
        out += reader.feed(stream[k : k + 5])
    assert out[0] == Packet(1, Instruction.PING, b"")
    assert isinstance(out[1], CorruptPacket) and out[1].id == 3
    assert out[2] == Packet(3, 0x55, bytes([0x87, 1, 2])) and out[2].error == 0x87 and out[2].data == b"\x01\x02"
    assert len(out) == 3 and reader.skipped_bytes == 3


# ---------------------------------------------------------------------------- emulator at packet level


def test_emulator_control_table_rules(bus: EmulatedDynamixelBus) -> None:
    port = dxl.PortHandler(bus.port)
    ph = dxl.PacketHandler(2.0)
    assert port.setBaudRate(4_000_000)
    try:
        model, result, error = ph.ping(port, 7)
        assert (model, result, error) == (1240, dxl.COMM_SUCCESS, 0)
        # broadcast PING: every servo answers, in ID order (the SDK's broadcastPing waits ~0.8 s: done by hand)
        port.writePort(encode_packet(BROADCAST_ID, Instruction.PING))
        reader, answers = PacketReader(), []
        deadline = time.monotonic() + 1.0
        while len(answers) < 16 and time.monotonic() < deadline:
            answers += reader.feed(port.readPort(1024))
        assert [(a.id, a.data) for a in answers if isinstance(a, Packet)] == [(i, b"\xd8\x04\x34") for i in range(16)]
        assert ph.write1ByteTxRx(port, 7, ct.TORQUE_ENABLE.address, 1) == (dxl.COMM_SUCCESS, 0)
        # EEPROM while torque is on: Access error; read-only item: Access error
        assert ph.write1ByteTxRx(port, 7, ct.OPERATING_MODE.address, 5) == (dxl.COMM_SUCCESS, StatusError.ACCESS)
        assert ph.write2ByteTxRx(port, 7, ct.MODEL_NUMBER.address, 1) == (dxl.COMM_SUCCESS, StatusError.ACCESS)
        # Goal Current above Current Limit: Data Limit error
        limit = bus.read_register(7, ct.CURRENT_LIMIT)
        assert ph.write2ByteTxRx(port, 7, ct.GOAL_CURRENT.address, limit + 1)[1] == StatusError.DATA_LIMIT
        assert ph.read4ByteTxRx(port, 7, ct.PRESENT_POSITION.address) == (2048, dxl.COMM_SUCCESS, 0)
        # plain SYNC_READ: one status packet per servo
        group = dxl.GroupSyncRead(port, ph, ct.PRESENT_POSITION.address, 4)
        for i in (2, 9, 4):
            group.addParam(i)
        assert group.txRxPacket() == dxl.COMM_SUCCESS
        assert [group.getData(i, ct.PRESENT_POSITION.address, 4) for i in (2, 9, 4)] == [2048] * 3
        assert ph.ping(port, 16)[1] == dxl.COMM_RX_TIMEOUT  # nobody there
    finally:
        port.closePort()


# ---------------------------------------------------------------------------- driver against the emulator


def test_connect_configures_every_servo(bus: EmulatedDynamixelBus, hand: LeapHandDriver) -> None:
    assert hand.connected
    assert [m.name for m in hand.models] == ["XC330-M288"] * 16
    assert bus.read_registers(ct.OPERATING_MODE) == [ct.MODE_CURRENT_BASED_POSITION] * 16
    assert bus.read_registers(ct.TORQUE_ENABLE) == [1] * 16
    side = set(SIDE_JOINTS)
    assert side == {0, 4, 8}
    assert bus.read_registers(ct.POSITION_P_GAIN) == [450 if k in side else 600 for k in range(16)]
    assert bus.read_registers(ct.POSITION_I_GAIN) == [0] * 16
    assert bus.read_registers(ct.POSITION_D_GAIN) == [150 if k in side else 200 for k in range(16)]
    assert bus.read_registers(ct.GOAL_CURRENT) == [350] * 16  # XC330: 1 mA per tick
    assert bus.read_registers(ct.GOAL_POSITION) == bus.read_registers(ct.PRESENT_POSITION)  # no jump


def test_command_writes_goal_ticks_in_real_convention(bus: EmulatedDynamixelBus, hand: LeapHandDriver) -> None:
    q_leap = np.linspace(-0.3, 1.2, 16)  # (16,) [rad]
    q_leap[1] = 5.0  # beyond Q_MAX: clipped
    q_leap[13] = -5.0  # below Q_MIN: clipped
    count = bus.instruction_counts["SYNC_WRITE"]
    hand.command(q_leap)
    hand.read()  # the bus handles packets in order: after this answer the write has been applied
    expected = np.rint((np.clip(q_leap, Q_MIN, Q_MAX) + math.pi) * 4096 / (2 * math.pi)).astype(int)
    assert bus.read_registers(ct.GOAL_POSITION) == expected.tolist()
    assert bus.instruction_counts["SYNC_WRITE"] == count + 1  # one packet per command
    assert expected[0] == round((-0.3 + math.pi) * 4096 / (2 * math.pi))
    hand.command(np.zeros(16))
    hand.read()
    assert bus.read_registers(ct.GOAL_POSITION) == [2048] * 16  # flat hand = pi = 2048 ticks


def test_read_returns_what_the_servos_hold(bus: EmulatedDynamixelBus, hand: LeapHandDriver) -> None:
    bus.freeze()
    rng = np.random.default_rng(2)
    pos = rng.integers(1000, 3000, 16)
    vel = rng.integers(-300, 300, 16)
    cur = rng.integers(-350, 350, 16)
    for i in range(16):
        bus.write_register(i, ct.PRESENT_POSITION, int(pos[i]))
        bus.write_register(i, ct.PRESENT_VELOCITY, int(vel[i]))
        bus.write_register(i, ct.PRESENT_CURRENT, int(cur[i]))
    t0 = time.monotonic()
    state = hand.read()
    assert t0 <= state.t <= time.monotonic()
    np.testing.assert_allclose(state.q, pos * 2 * math.pi / 4096 - math.pi, atol=1e-12)
    np.testing.assert_allclose(state.dq, vel * 0.229 * 2 * math.pi / 60, atol=1e-12)
    np.testing.assert_allclose(state.current_ma, cur * 1.0, atol=1e-12)
    assert state.q.dtype == np.float64 and state.q.shape == state.dq.shape == state.current_ma.shape == (16,)


def test_plain_sync_read_matches_fast(bus: EmulatedDynamixelBus) -> None:
    with (
        LeapHandDriver(config(bus.port)) as fast,
        LeapHandDriver(config(bus.port, fast_sync_read=False)) as plain,
    ):
        bus.freeze()
        a, b = fast.read(), plain.read()
    np.testing.assert_array_equal(a.q, b.q)
    assert bus.instruction_counts["SYNC_READ"] > 0 and bus.instruction_counts["FAST_SYNC_READ"] > 0


def test_servo_converges_toward_goal(hand: LeapHandDriver) -> None:
    target = np.zeros(16)  # (16,) [rad]
    target[[1, 2, 5, 9, 14]] = [1.0, 0.8, 0.5, 1.2, -0.6]
    hand.command(target)
    first = hand.read()
    deadline = time.monotonic() + 2.0
    peak_speed = 0.0
    while True:
        state = hand.read()
        peak_speed = max(peak_speed, float(np.abs(state.dq).max()))
        if np.abs(state.q - target).max() < 0.01 or time.monotonic() > deadline:
            break
        time.sleep(0.005)
    assert np.abs(first.q - target).max() > 0.3  # it had to move
    np.testing.assert_allclose(state.q, target, atol=0.01)
    assert peak_speed > 1.0  # [rad/s]: Present Velocity reported the motion


def test_disconnect_turns_torque_off_and_port_reopens(bus: EmulatedDynamixelBus) -> None:
    hand = LeapHandDriver(config(bus.port))
    for _ in range(2):
        hand.connect()
        assert bus.read_registers(ct.TORQUE_ENABLE) == [1] * 16
        hand.disconnect()
        # the torque-off broadcast has no answer to wait for
        assert wait_for(lambda: bus.read_registers(ct.TORQUE_ENABLE) == [0] * 16)
    hand.disconnect()  # twice is fine


# ---------------------------------------------------------------------------- error paths


def test_methods_before_connect_raise() -> None:
    hand = LeapHandDriver(LeapHandConfig(port="/dev/null-leap"))
    with pytest.raises(NotConnectedError, match="connect"):
        hand.read()
    with pytest.raises(NotConnectedError):
        hand.command(np.zeros(16))
    with pytest.raises(NotConnectedError):
        hand.reboot()


def test_port_that_does_not_exist() -> None:
    hand = LeapHandDriver(LeapHandConfig(port="/dev/ttyUSB_whirl_missing"))
    with pytest.raises(DeviceConnectionError, match=r"cannot open /dev/ttyUSB_whirl_missing.*by-id"):
        hand.connect()
    assert not hand.connected


def test_missing_servos_are_named() -> None:
    with EmulatedDynamixelBus(ids=[i for i in range(16) if i not in (3, 11)]) as bus:
        hand = LeapHandDriver(config(bus.port, retries=1))
        with pytest.raises(DeviceConnectionError, match=r"servos \[3, 11\] did not answer.*14 of 16"):
            hand.connect()
        assert not hand.connected
        assert bus.read_registers(ct.TORQUE_ENABLE) == [0] * 14  # nothing was switched on


def test_a_connect_that_fails_halfway_leaves_no_servo_stiff(bus: EmulatedDynamixelBus) -> None:
    """Servo 9 refuses Torque Enable = 1: the connect fails (ProtocolError), and servos 0-8, switched on before it,
    are switched off again (a failed connect is never `connected`, so `disconnect` would not do it)."""
    s9 = bus.servo(9)
    check = s9.check_write

    def refuse_torque(address: int, data: bytes) -> int:
        if address == ct.TORQUE_ENABLE.address and data[:1] == b"\x01":
            return StatusError.RESULT_FAIL
        return check(address, data)

    s9.check_write = refuse_torque  # type: ignore[method-assign]
    hand = LeapHandDriver(config(bus.port))
    with pytest.raises(ProtocolError):
        hand.connect()
    assert not hand.connected
    assert wait_for(lambda: bus.read_registers(ct.TORQUE_ENABLE) == [0] * 16)


def test_wrong_baud_rate_finds_nobody() -> None:
    with EmulatedDynamixelBus(baudrate=1_000_000) as bus:
        hand = LeapHandDriver(config(bus.port, retries=0, latency_timer_ms=3.0))  # 16 silent pings: keep short
        with pytest.raises(DeviceConnectionError, match=r"no servo answered.*4000000 baud.*power"):
            hand.connect()
        with LeapHandDriver(config(bus.port, baudrate=1_000_000)) as right:
            assert right.read().q.shape == (16,)


def test_unplug_mid_run_times_out_after_retries(bus: EmulatedDynamixelBus, hand: LeapHandDriver) -> None:
    hand.read()
    bus.unplug()
    before = hand.stats.transactions
    with pytest.raises(DeviceTimeoutError, match=r"failed 4 times: \[TxRxResult\] There is no status packet"):
        hand.read()
    assert hand.stats.transactions - before == 4  # retries=3 -> 4 tries
    bus.replug()
    assert hand.read().q.shape == (16,)  # the link recovers


def test_vanished_port_raises_connection_error() -> None:
    bus = EmulatedDynamixelBus()
    hand = LeapHandDriver(config(bus.port)).connect()
    bus.close()  # like pulling the USB adapter: the device node goes away
    with pytest.raises(DeviceConnectionError, match="serial port .* failed"):
        hand.read()
    hand.disconnect()  # still safe
    assert not hand.connected


def test_one_unplugged_servo_breaks_the_read(bus: EmulatedDynamixelBus, hand: LeapHandDriver) -> None:
    bus.unplug([6])
    with pytest.raises(ProtocolError, match="Incorrect status packet.*stopped answering"):
        hand.read()  # fast sync read: the chain's packet is cut short at servo 6


def test_one_corrupt_packet_is_retried(bus: EmulatedDynamixelBus, hand: LeapHandDriver) -> None:
    bus.freeze()
    bus.write_register(5, ct.PRESENT_POSITION, 3000)
    bus.corrupt_next(1)
    state = hand.read()
    assert state.q[5] == pytest.approx(3000 * 2 * math.pi / 4096 - math.pi)
    assert hand.stats.failures == {"[TxRxResult] Incorrect status packet!": 1}
    bus.drop_next(1)
    hand.read()
    assert hand.stats.failures["[TxRxResult] There is no status packet!"] == 1


def test_plain_sync_read_retries_one_bad_servo_packet(bus: EmulatedDynamixelBus) -> None:
    with LeapHandDriver(config(bus.port, fast_sync_read=False)) as hand:
        bus.corrupt_next(1)  # servo 0's packet of the 16
        hand.read()
        assert sum(hand.stats.failures.values()) == 1


def test_corrupt_forever_raises_protocol_error(bus: EmulatedDynamixelBus, hand: LeapHandDriver) -> None:
    bus.corrupt_next(10**6)
    with pytest.raises(ProtocolError, match=r"failed 4 times: \[TxRxResult\] Incorrect status packet!"):
        hand.read()


def test_hardware_error_then_reboot(bus: EmulatedDynamixelBus, hand: LeapHandDriver) -> None:
    bus.set_hardware_error(5, 1 << 5)  # overload
    assert bus.read_register(5, ct.TORQUE_ENABLE) == 0  # the servo shut itself down
    with pytest.raises(ProtocolError, match=r"servo 5: overload.*reboot\(\)"):
        hand.read()
    assert hand.hardware_errors == {5: 0x20}
    hand.reboot()
    assert hand.hardware_errors == {}
    assert bus.read_register(5, ct.HARDWARE_ERROR_STATUS) == 0
    assert bus.read_register(5, ct.TORQUE_ENABLE) == 1
    assert bus.read_register(5, ct.OPERATING_MODE) == ct.MODE_CURRENT_BASED_POSITION
    assert bus.read_register(5, ct.POSITION_P_GAIN) == 600
    hand.read()


def test_hardware_error_at_connect(bus: EmulatedDynamixelBus) -> None:
    bus.set_hardware_error(2, 1 << 2)
    with pytest.raises(DeviceConnectionError, match=r"servo 2: overheating.*reboot_on_hardware_error"):
        LeapHandDriver(config(bus.port)).connect()
    with LeapHandDriver(config(bus.port, reboot_on_hardware_error=True)) as hand:
        assert bus.read_register(2, ct.TORQUE_ENABLE) == 1
        hand.read()


def test_servo_refusing_goal_current_is_reported(bus: EmulatedDynamixelBus) -> None:
    bus.write_register(9, ct.CURRENT_LIMIT, 200)  # below the 350 mA the driver asks for
    with pytest.raises(ProtocolError, match=r"Goal Current = 350 to servo 9.*exceeds the limit"):
        LeapHandDriver(config(bus.port)).connect()


def test_command_validates_input(hand: LeapHandDriver) -> None:
    with pytest.raises(InvalidInputError, match=r"shape \(16,\)"):
        hand.command(np.zeros(15))
    bad = np.zeros(16)
    bad[4] = np.nan
    with pytest.raises(InvalidInputError, match=r"non-finite at joints \[4\]"):
        hand.command(bad)


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match=r"baudrate must be one of \[9600, .*4000000\]"):
        LeapHandConfig(baudrate=12345)
    with pytest.raises(ConfigError, match="16 distinct integers"):
        LeapHandConfig(ids=(0, 1, 2))
    with pytest.raises(ConfigError, match="16 distinct integers"):
        LeapHandConfig(ids=(0,) * 16)
    with pytest.raises(ConfigError, match=r"kp must be an integer in 0\.\.16383"):
        LeapHandConfig(kp=-1)
    with pytest.raises(ConfigError, match="current_limit_ma"):
        LeapHandConfig(current_limit_ma=0)
    with pytest.raises(ConfigError, match="retries"):
        LeapHandConfig(retries=-1)
    with pytest.raises(ConfigError, match="port"):
        LeapHandConfig(port="")
    cfg = LeapHandConfig(ids=list(range(16)))  # type: ignore[arg-type]
    assert cfg.ids == tuple(range(16))
    assert cfg.gains(0) == (450, 0, 150) and cfg.gains(1) == (600, 0, 200)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"baudrate": 115201}, r"baudrate must be one of \[9600, "),
        ({"ids": [3, 300]}, r"servo IDs must be in 0..252, got 300"),
        ({"model_number": 7}, r"unsupported Dynamixel model number 7; supported: 1240 \(XC330-M288\)"),
    ],
)
def test_emulator_refuses_bad_arguments_with_a_config_error(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        EmulatedDynamixelBus(**kwargs)  # type: ignore[arg-type]
