"""The real LEAP Hand: 16 DYNAMIXEL X-series servos (XC330-M288) on one Protocol 2.0 bus, via dynamixel_sdk.

Setup it performs on `connect()`, following the LEAP Hand API (leap-hand/LEAP_Hand_API, python/main.py
`LeapNode.__init__`, whose defaults `LeapHandConfig` copies): open the port at 4 Mbps, ping every servo,
then per servo torque off, Operating Mode 5 (current-based position: a position servo whose current is
capped by Goal Current), Position P/I/D gains 600/0/200 with P and D scaled by 0.75 on the three finger
abduction joints (motor IDs 0, 4, 8 in LEAP's code: "side to side should be a bit less"), Goal Current
350 mA (LEAP writes its `curr_lim` to Goal Current, address 102; the EEPROM Current Limit, address 38,
is left as configured), Goal Position = Present Position (so the hand does not jump), torque on.

In the loop: `command()` is one SYNC_WRITE of Goal Position (no answer on the bus); `read()` is one
FAST_SYNC_READ (LEAP's `DynamixelReader.read` uses `fastSyncRead`, falling back to plain sync read) of
the 10 contiguous bytes Present Current (126, int16), Present Velocity (128, int32), Present Position
(132, int32). Conventions: the real hand reads pi rad (2048 ticks) for the flat hand, whirl uses
0 = flat (`retarget.convention.sim_to_real`); position 4096 ticks/rev, velocity 0.229 rpm/tick, current
per model (1 mA/tick on XC330).

A failed transaction (no answer, bad CRC) is retried `retries` times, then raises DeviceTimeoutError (no
status packet) or ProtocolError (corrupt packet, servo error, latched hardware error), with the
dynamixel_sdk text. The servos' own processing errors (e.g. Goal Current above Current Limit) raise
ProtocolError; a latched hardware error (overload, overheating...) turns the servo's torque off and
raises ProtocolError from `read()` until `reboot()`.

Two departures from plain dynamixel_sdk, both inside `_PortHandler`:
* `readPort` waits in `select()` for the first byte (up to the packet deadline) instead of the SDK's
  busy-poll of a non-blocking read: same results, no core spinning at 100%, and it lets an in-process
  emulator thread run. (POSIX only; elsewhere the SDK's loop is kept.)
* the packet timeout is the SDK's formula, `tx_time * bytes + 2 * latency_timer + 2 ms`, with the USB
  latency timer configurable (`latency_timer_ms`, SDK constant 16). After
  `echo 1 > /sys/bus/usb-serial/devices/ttyUSB0/latency_timer` (the LEAP readme's latency advice), set it
  to 1 so a silent bus fails in ~4 ms instead of ~34 ms.

Baud rate on a pty: pyserial sets 4 Mbps through the standard termios path (B4000000 is a Linux
constant; no custom-baud ioctl), and a pty accepts and stores it, so the emulator works unchanged.

The driver is not thread-safe: call it from one thread.
"""

from __future__ import annotations

import logging
import os
import select
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import dynamixel_sdk as dxl
import numpy as np
from numpy.typing import NDArray

from retarget.convention import JOINT_NAMES, N_JOINTS, Q_MAX, Q_MIN, REAL_OFFSET
from retarget.errors import ConfigError, InvalidInputError
from teleop.dynamixel import control_table as ct
from teleop.errors import DeviceConnectionError, DeviceTimeoutError, ProtocolError
from teleop.interfaces import Hand, HandState

log = logging.getLogger(__name__)

try:  # pyserial lets termios.error (not an OSError) escape when the device node vanishes mid-call
    import termios

    _PORT_ERRORS: tuple[type[Exception], ...] = (OSError, termios.error)
except ImportError:  # pragma: no cover - Windows
    _PORT_ERRORS = (OSError,)

#: Baud rates both the X series and dynamixel_sdk's PortHandler support [bit/s].
VALID_BAUDRATES: tuple[int, ...] = (9_600, 57_600, 115_200, 1_000_000, 2_000_000, 3_000_000, 4_000_000)
#: Joints whose P and D gains LEAP scales down: the MCP side (abduction) joints, indices (0, 4, 8).
SIDE_JOINTS: tuple[int, ...] = tuple(k for k, name in enumerate(JOINT_NAMES) if name.endswith("_side"))
_MAX_GAIN = 16_383  # X-series Position P/I/D gain range 0..16383
_STATE_DTYPE = np.dtype([("current", "<i2"), ("velocity", "<i4"), ("position", "<i4")])  # 126..135
_FAST_CHUNK = ct.PRESENT_CUR_VEL_POS_SIZE + 4  # ERR + ID + data + CRC per servo in a fast sync read
_REBOOT_TIMEOUT_S = 3.0


@dataclass(frozen=True)
class LeapHandConfig:
    """How to reach and tune the hand. Defaults are the LEAP Hand API's (python/main.py)."""

    port: str = "/dev/ttyUSB0"  # /dev/serial/by-id/... is stable across reboots
    baudrate: int = 4_000_000  # [bit/s], must match the servos' Baud Rate
    ids: tuple[int, ...] = tuple(range(N_JOINTS))  # motor ID of each joint, in retarget.convention order
    kp: int = 600  # Position P Gain [control-table units, KPP/128]
    ki: int = 0  # Position I Gain [KPI/65536]
    kd: int = 200  # Position D Gain [KPD/16]
    side_gain_scale: float = 0.75  # kp and kd factor on SIDE_JOINTS (LEAP: kP * 0.75, kD * 0.75)
    current_limit_ma: float = 350.0  # written to Goal Current [mA] (LEAP: 350 lite, 550 full motors)
    retries: int = 3  # retries after a failed transaction (so retries + 1 tries)
    latency_timer_ms: float = 16.0  # USB-serial latency timer used in the packet timeout [ms]
    fast_sync_read: bool = True  # FAST_SYNC_READ (0x8A) if True, else SYNC_READ (0x82)
    reboot_on_hardware_error: bool = False  # on connect, reboot servos with a latched hardware error

    def __post_init__(self) -> None:
        if not isinstance(self.port, str) or not self.port:
            raise ConfigError(f"port must be a device path such as '/dev/ttyUSB0', got {self.port!r}")
        if self.baudrate not in VALID_BAUDRATES:
            raise ConfigError(f"baudrate must be one of {list(VALID_BAUDRATES)}, got {self.baudrate!r}")
        ids = tuple(self.ids)
        object.__setattr__(self, "ids", ids)
        if (
            len(ids) != N_JOINTS
            or len(set(ids)) != N_JOINTS
            or not all(isinstance(i, int) and 0 <= i <= 252 for i in ids)
        ):
            raise ConfigError(f"ids must be {N_JOINTS} distinct integers in 0..252 (LEAP: 0..15), got {ids!r}")
        for name in ("kp", "ki", "kd"):
            value = getattr(self, name)
            if not isinstance(value, int) or not 0 <= value <= _MAX_GAIN:
                raise ConfigError(f"{name} must be an integer in 0..{_MAX_GAIN}, got {value!r}")
        if not 0.0 < self.side_gain_scale <= 1.0:
            raise ConfigError(f"side_gain_scale must be in (0, 1], got {self.side_gain_scale!r}")
        if not 0.0 < self.current_limit_ma <= 5000.0:
            raise ConfigError(f"current_limit_ma must be in (0, 5000] mA, got {self.current_limit_ma!r}")
        if not isinstance(self.retries, int) or not 0 <= self.retries <= 20:
            raise ConfigError(f"retries must be an integer in 0..20, got {self.retries!r}")
        if not 0.0 <= self.latency_timer_ms <= 255.0:
            raise ConfigError(f"latency_timer_ms must be in [0, 255] ms, got {self.latency_timer_ms!r}")

    def gains(self, joint: int) -> tuple[int, int, int]:
        """(P, I, D) gains for joint index `joint`."""
        scale = self.side_gain_scale if joint in SIDE_JOINTS else 1.0
        return round(self.kp * scale), self.ki, round(self.kd * scale)


class _PortHandler(dxl.PortHandler):
    """dynamixel_sdk's PortHandler with a select()-based wait and a configurable latency timer."""

    def __init__(self, port_name: str, latency_timer_ms: float) -> None:
        super().__init__(port_name)
        self.latency_timer_ms = latency_timer_ms
        self._wait = os.name == "posix"

    def setPacketTimeout(self, packet_length: int) -> None:
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = self.tx_time_per_byte * packet_length + self.latency_timer_ms * 2.0 + 2.0

    def readPort(self, length: int) -> bytes:
        if self._wait:
            remaining_s = (self.packet_timeout - self.getTimeSinceStart()) / 1000.0
            if remaining_s > 0.0:
                select.select([self.ser.fileno()], [], [], remaining_s)
        data: bytes = self.ser.read(length)
        return data


@dataclass
class LinkStats:
    """Transaction counters since connect."""

    transactions: int = 0
    failures: dict[str, int] = field(default_factory=dict)  # dynamixel_sdk result text -> count

    def fail(self, text: str) -> None:
        self.failures[text] = self.failures.get(text, 0) + 1


class LeapHandDriver(Hand):
    """The real LEAP hand through dynamixel_sdk (see the module docstring for what it writes)."""

    name = "LEAP hand"

    def __init__(self, config: LeapHandConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else LeapHandConfig()
        cfg = self.config
        n = len(cfg.ids)
        self._ph = dxl.PacketHandler(2.0)
        self._port: _PortHandler | None = None
        self._ids_param = list(cfg.ids)
        # SYNC_WRITE parameters [id, 4 bytes] * 16, kept between calls; numpy writes the ticks in place.
        # (GroupSyncWrite.txPacket is syncWriteTxOnly on a param list it rebuilds from a dict every call.)
        self._goal_param = bytearray(5 * n)
        self._goal_param[0::5] = bytes(cfg.ids)
        self._goal_bytes = np.frombuffer(self._goal_param, dtype=np.uint8).reshape(n, 5)[:, 1:]
        self._q_work = np.empty(n, dtype=np.float64)  # (16,) [rad] -> [ticks] scratch
        self._goal_ticks = np.zeros(n, dtype="<i4")  # (16,) [position ticks]
        self._raw = bytearray(n * ct.PRESENT_CUR_VEL_POS_SIZE)  # last read, 10 bytes per servo
        self._errors = bytearray(n)  # status error byte per servo of the last read
        self._ma_per_tick = np.ones(n, dtype=np.float64)  # (16,) [mA/tick]
        #: The model of each servo, in joint order (known after connect).
        self.models: tuple[ct.ModelInfo, ...] = ()
        #: Latched Hardware Error Status by motor ID, as last seen.
        self.hardware_errors: dict[int, int] = {}
        self.stats = LinkStats()

    # ------------------------------------------------------------------ Device

    def _connect(self) -> None:
        cfg = self.config
        port = _PortHandler(cfg.port, cfg.latency_timer_ms)
        try:
            opened = port.setBaudRate(cfg.baudrate)  # opens the port (PortHandler.openPort does the same)
        except _PORT_ERRORS as e:
            raise DeviceConnectionError(
                f"{self.name}: cannot open {cfg.port}: {e}. Check that the hand's USB cable is plugged in, that "
                f"the port name is right (ls /dev/serial/by-id), that no other program (Dynamixel Wizard) "
                f"holds it, and that you may open it (dialout group, or chmod 666 the port)"
            ) from e
        if not opened:
            raise DeviceConnectionError(f"{self.name}: {cfg.port} refused baud rate {cfg.baudrate}")
        self._port = port
        self.stats = LinkStats()
        try:
            self._setup()
        except BaseException:
            self._disconnect()  # (torque off too: the servos switched on before the failure must not stay stiff)
            raise

    def _disconnect(self) -> None:
        port = self._port
        if port is None:
            return
        try:
            # One broadcast SYNC_WRITE Torque Enable = 0: needs no answer, so it cannot hang on a dead bus.
            param = bytearray()
            for dxl_id in self.config.ids:
                param += bytes((dxl_id, 0))
            port.is_using = False
            result = self._ph.syncWriteTxOnly(port, ct.TORQUE_ENABLE.address, 1, param, len(param))
            if result != dxl.COMM_SUCCESS:
                log.warning("%s: torque off failed: %s", self.name, self._ph.getTxRxResult(result))
            if port.ser is not None:
                port.ser.flush()  # tcdrain: the packet must be on the wire before the port closes
        except _PORT_ERRORS as e:
            log.warning("%s: torque off failed, port error: %s", self.name, e)
        finally:
            self._close_port()

    def _close_port(self) -> None:
        port, self._port = self._port, None
        if port is not None and port.ser is not None:
            try:
                port.closePort()
            except _PORT_ERRORS as e:  # pragma: no cover - closing a vanished device
                log.warning("%s: closing %s: %s", self.name, self.config.port, e)

    # ------------------------------------------------------------------ Hand

    def command(self, q_leap: NDArray[np.float64]) -> None:
        """Goal position `q_leap  # (16,) [rad]`, sim convention, clipped to Q_MIN/Q_MAX: one SYNC_WRITE."""
        self._require_connected()
        q = np.asarray(q_leap, dtype=np.float64)
        if q.shape != (N_JOINTS,):
            raise InvalidInputError(f"q_leap must have shape ({N_JOINTS},), got {q.shape}")
        if not np.isfinite(q).all():
            bad = np.flatnonzero(~np.isfinite(q)).tolist()
            raise InvalidInputError(f"q_leap must be finite; non-finite at joints {bad}")
        work = self._q_work
        np.clip(q, Q_MIN, Q_MAX, out=work)
        work += REAL_OFFSET  # sim -> real convention (pi = flat)
        work *= ct.POSITION_TICKS_PER_RAD
        np.rint(work, out=work)
        self._goal_ticks[:] = work
        self._write_goal_ticks()

    def read(self) -> HandState:
        """Present position/velocity/current of every servo, in one sync read. Sim convention."""
        self._require_connected()
        self._sync_read()
        t = time.monotonic()
        self._check_errors(self._errors)
        state = np.frombuffer(self._raw, dtype=_STATE_DTYPE)
        q = state["position"] * ct.RAD_PER_POSITION_TICK
        q -= REAL_OFFSET
        dq = state["velocity"] * ct.RAD_S_PER_VELOCITY_TICK
        current_ma = state["current"] * self._ma_per_tick
        return HandState(t=t, q=q, dq=dq, current_ma=current_ma)

    # ------------------------------------------------------------------ extras

    def reboot(self, ids: Iterable[int] | None = None) -> None:
        """Reboot servos (default: those with a latched hardware error, else all) to clear their hardware
        error, configure them again and re-enable their torque. Every servo's goal is then set to its
        present position: the hand stops where it is until the next `command()`."""
        self._require_connected()
        targets = list(self.hardware_errors) if ids is None else list(ids)
        if ids is None and not targets:
            targets = list(self.config.ids)
        unknown = sorted(set(targets) - set(self.config.ids))
        if unknown:
            raise InvalidInputError(f"reboot: IDs {unknown} are not in the configured ids {list(self.config.ids)}")
        self._reboot(targets)
        joints = [self.config.ids.index(i) for i in targets]
        self._configure(joints)
        self._hold_present()
        self._torque(joints, on=True)

    # ------------------------------------------------------------------ internals

    @property
    def _p(self) -> _PortHandler:
        assert self._port is not None
        return self._port

    def _setup(self) -> None:
        cfg = self.config
        models: list[int] = []
        alerts: list[int] = []
        missing: list[int] = []
        for dxl_id in cfg.ids:
            try:
                model, error = self._ping(dxl_id)
            except (DeviceTimeoutError, ProtocolError):
                missing.append(dxl_id)
                continue
            models.append(model)
            if error & 0x80:
                alerts.append(dxl_id)
        if missing:
            found = [i for i in cfg.ids if i not in missing]
            where = f"{cfg.port} at {cfg.baudrate} baud"
            if not found:
                raise DeviceConnectionError(
                    f"{self.name}: no servo answered on {where} (missing IDs {missing}). Check that the hand "
                    f"has 5 V power (the servo LEDs blink at power-up), that {cfg.port} is the hand's port "
                    f"(ls /dev/serial/by-id), and that the servos are set to {cfg.baudrate} baud (Dynamixel Wizard)"
                )
            raise DeviceConnectionError(
                f"{self.name}: servos {missing} did not answer on {where} ({len(found)} of {len(cfg.ids)} "
                f"found: {found}). Check the cables to those servos, their IDs and baud rate (Dynamixel "
                f"Wizard), and the 5 V supply"
            )
        try:
            self.models = tuple(ct.model_info(m) for m in models)
        except KeyError as e:
            raise DeviceConnectionError(f"{self.name}: {e.args[0]}") from None
        self._ma_per_tick[:] = [m.ma_per_current_tick for m in self.models]
        if alerts:
            self._read_hardware_errors(alerts)
            if not cfg.reboot_on_hardware_error:
                raise DeviceConnectionError(
                    f"{self.name}: servos report a latched hardware error: {self._describe_alerts(alerts)}. "
                    f"Power-cycle the hand, or connect with LeapHandConfig(reboot_on_hardware_error=True)"
                )
            self._reboot(alerts)
        joints = list(range(len(cfg.ids)))
        self._torque(joints, on=False)
        self._configure(joints)
        self._hold_present()
        self._torque(joints, on=True)

    def _transact(self, what: str, attempt: Callable[[], tuple[int, int]]) -> int:
        """Run `attempt` (returns dynamixel_sdk's (comm result, status error)) until it succeeds, at most
        retries + 1 times; return the status error byte. Raise the typed error after the last failure."""
        port = self._p
        last = dxl.COMM_SUCCESS
        for _ in range(self.config.retries + 1):
            self.stats.transactions += 1
            try:
                result, error = attempt()
            except _PORT_ERRORS as e:
                port.is_using = False
                raise DeviceConnectionError(
                    f"{self.name}: {what}: serial port {self.config.port} failed: {e}. Was the USB cable unplugged?"
                ) from e
            if result == dxl.COMM_SUCCESS:
                return error
            port.is_using = False
            last = result
            self.stats.fail(self._ph.getTxRxResult(result))
        text = self._ph.getTxRxResult(last)
        msg = f"{self.name} on {self.config.port}: {what} failed {self.config.retries + 1} times: {text}"
        if last == dxl.COMM_RX_TIMEOUT:
            raise DeviceTimeoutError(f"{msg} (no answer: check the hand's power and cables)")
        if last == dxl.COMM_RX_CORRUPT:
            raise ProtocolError(
                f"{msg} (a garbled or truncated status packet: noise on the bus, a loose cable, or a servo "
                f"in the chain that stopped answering)"
            )
        raise DeviceConnectionError(msg)

    def _ping(self, dxl_id: int) -> tuple[int, int]:
        out = [0]

        def attempt() -> tuple[int, int]:
            out[0], result, error = self._ph.ping(self._p, dxl_id)
            return result, error

        error = self._transact(f"ping servo {dxl_id}", attempt)
        return out[0], error

    def _write(self, dxl_id: int, reg: ct.Register, value: int) -> None:
        data = list(reg.encode(value))

        def attempt() -> tuple[int, int]:
            result, error = self._ph.writeTxRx(self._p, dxl_id, reg.address, reg.size, data)
            return result, error

        what = f"writing {reg.name} = {value} to servo {dxl_id}"
        error = self._transact(what, attempt)
        if error & 0x7F:
            raise ProtocolError(f"{self.name}: {what}: {self._ph.getRxPacketError(error & 0x7F)}")
        if error & 0x80 and reg is ct.TORQUE_ENABLE and value:
            self._read_hardware_errors([dxl_id])
            raise ProtocolError(f"{self.name}: cannot enable torque: {self._describe_alerts([dxl_id])}")

    def _read1(self, dxl_id: int, reg: ct.Register) -> int:
        out = [0]

        def attempt() -> tuple[int, int]:
            data, result, error = self._ph.readTxRx(self._p, dxl_id, reg.address, reg.size)
            if result == dxl.COMM_SUCCESS and len(data) == reg.size and not error & 0x7F:
                out[0] = reg.decode(bytes(data))
            return result, error

        what = f"reading {reg.name} of servo {dxl_id}"
        error = self._transact(what, attempt)
        if error & 0x7F:  # (an error status carries no data: the SDK hands back the CRC's bytes in its place)
            raise ProtocolError(f"{self.name}: {what}: the servo answered with error {error & 0x7F:#04x}, no value")
        return out[0]

    def _torque(self, joints: list[int], *, on: bool) -> None:
        for k in joints:
            self._write(self.config.ids[k], ct.TORQUE_ENABLE, int(on))

    def _configure(self, joints: list[int]) -> None:
        """Per servo (torque must be off): current-based position mode, gains, Goal Current."""
        cfg = self.config
        for k in joints:
            dxl_id = cfg.ids[k]
            p, i, d = cfg.gains(k)
            self._write(dxl_id, ct.OPERATING_MODE, ct.MODE_CURRENT_BASED_POSITION)
            self._write(dxl_id, ct.POSITION_P_GAIN, p)
            self._write(dxl_id, ct.POSITION_I_GAIN, i)
            self._write(dxl_id, ct.POSITION_D_GAIN, d)
            goal_current = round(cfg.current_limit_ma / self.models[k].ma_per_current_tick)
            self._write(dxl_id, ct.GOAL_CURRENT, goal_current)

    def _hold_present(self) -> None:
        """Goal Position := Present Position on every servo (before torque on: no jump)."""
        self._sync_read()
        self._goal_ticks[:] = np.frombuffer(self._raw, dtype=_STATE_DTYPE)["position"]
        self._write_goal_ticks()

    def _write_goal_ticks(self) -> None:
        self._goal_bytes[:] = self._goal_ticks.view(np.uint8).reshape(-1, 4)
        param, size = self._goal_param, len(self._goal_param)
        address, width = ct.GOAL_POSITION.address, ct.GOAL_POSITION.size

        def attempt() -> tuple[int, int]:
            return self._ph.syncWriteTxOnly(self._p, address, width, param, size), 0

        self._transact("sync write of Goal Position", attempt)

    def _sync_read(self) -> None:
        """One (fast) sync read of Present Current/Velocity/Position into self._raw and self._errors."""
        n = len(self._ids_param)
        address, width = ct.PRESENT_CUR_VEL_POS_ADDRESS, ct.PRESENT_CUR_VEL_POS_SIZE
        ids = self._ids_param
        port, ph = self._p, self._ph
        fast = self.config.fast_sync_read

        # GroupSyncRead would do the same exchange but drop each servo's error byte (hardware alerts), so
        # this calls the packet handler's two halves directly.
        def attempt() -> tuple[int, int]:
            result = ph.syncReadTx(port, address, width, ids, n, fast)
            if result != dxl.COMM_SUCCESS:
                return result, 0
            if fast:
                data, result, _ = ph.fastSyncReadRx(port, dxl.BROADCAST_ID, n * _FAST_CHUNK)
                if result != dxl.COMM_SUCCESS:
                    return result, 0
                chunks = np.frombuffer(bytes(data), dtype=np.uint8)
                if chunks.size != n * _FAST_CHUNK:
                    return dxl.COMM_RX_CORRUPT, 0
                chunks = chunks.reshape(n, _FAST_CHUNK)
                if chunks[:, 1].tolist() != ids:
                    return dxl.COMM_RX_CORRUPT, 0
                self._errors[:] = chunks[:, 0].tobytes()
                self._raw[:] = chunks[:, 2 : 2 + width].tobytes()
                return dxl.COMM_SUCCESS, 0
            for k, dxl_id in enumerate(ids):
                data, result, error = ph.readRx(port, dxl_id, width)
                if result != dxl.COMM_SUCCESS:
                    return result, 0
                if len(data) != width:
                    return dxl.COMM_RX_CORRUPT, 0
                self._errors[k] = error
                self._raw[k * width : (k + 1) * width] = bytes(data)
            return dxl.COMM_SUCCESS, 0

        self._transact(f"{'fast ' if fast else ''}sync read of {n} servos", attempt)

    def _check_errors(self, errors: bytearray) -> None:
        if not any(errors):
            if self.hardware_errors:
                self.hardware_errors = {}
            return
        ids = self.config.ids
        failed = [(ids[k], e & 0x7F) for k, e in enumerate(errors) if e & 0x7F]
        if failed:
            text = "; ".join(f"servo {i}: {self._ph.getRxPacketError(e)}" for i, e in failed)
            raise ProtocolError(f"{self.name}: sync read: {text}")
        alerts = [ids[k] for k, e in enumerate(errors) if e & 0x80]
        self._read_hardware_errors(alerts)
        raise ProtocolError(
            f"{self.name}: hardware error: {self._describe_alerts(alerts)}; those servos have turned their "
            f"torque off. Remove the cause (a blocked finger, heat), then call reboot() or power-cycle the hand"
        )

    def _read_hardware_errors(self, ids: list[int]) -> None:
        for dxl_id in ids:
            self.hardware_errors[dxl_id] = self._read1(dxl_id, ct.HARDWARE_ERROR_STATUS)

    def _describe_alerts(self, ids: list[int]) -> str:
        return "; ".join(f"servo {i}: {ct.describe_hardware_error(self.hardware_errors.get(i, 0))}" for i in ids)

    def _reboot(self, ids: list[int]) -> None:
        for dxl_id in ids:

            def attempt(dxl_id: int = dxl_id) -> tuple[int, int]:
                result, error = self._ph.reboot(self._p, dxl_id)
                return result, error

            self._transact(f"reboot of servo {dxl_id}", attempt)
        deadline = time.monotonic() + _REBOOT_TIMEOUT_S
        for dxl_id in ids:  # a servo is silent while it boots
            while True:
                try:
                    _, result, _ = self._ph.ping(self._p, dxl_id)
                except _PORT_ERRORS as e:
                    self._p.is_using = False
                    raise DeviceConnectionError(
                        f"{self.name}: waiting for servo {dxl_id} after its reboot: serial port "
                        f"{self.config.port} failed: {e}. Was the USB cable unplugged?"
                    ) from e
                if result == dxl.COMM_SUCCESS:
                    break
                self._p.is_using = False
                if time.monotonic() > deadline:
                    raise DeviceTimeoutError(f"{self.name}: servo {dxl_id} did not come back after a reboot")
                time.sleep(0.01)
            self.hardware_errors.pop(dxl_id, None)
