"""An emulated DYNAMIXEL bus on a pseudo-terminal: a chain of X-series servos that speaks Protocol 2.0.

`EmulatedDynamixelBus` opens a pty; its slave side (`.port`, e.g. /dev/pts/3) is what a driver opens
instead of /dev/ttyUSB0, so the real driver (dynamixel_sdk, pyserial, termios) runs unchanged. A thread
reads instruction packets from the master side and answers as the servos on a real half-duplex bus
would:

* PING (one ID or broadcast: every servo answers, in ID order), READ, WRITE, SYNC_WRITE (no answer),
  SYNC_READ (each listed servo answers its own status packet, in the order the instruction lists them),
  FAST_SYNC_READ (one combined status packet), REBOOT. Other instructions get an Instruction error.
* Control-table rules of the X series: EEPROM items (address < 64) refuse writes while torque is on,
  read-only items refuse writes (Access error), Goal Current above Current Limit is a Data Limit error,
  an unknown Operating Mode a Data Range error, a bad instruction CRC a CRC error; Status Return Level
  (0: PING only, 1: PING and READ, 2: all) is honoured.
* Baud rate: the pty carries no bits, but it does carry the termios speed the driver set. A servo only
  hears the host when that speed equals its own Baud Rate register, as on a real bus, so a driver at
  the wrong baud rate sees no servo at all.
* Servo model (position modes with torque on): Present Position approaches Goal Position as a first
  order lag (time constant `time_constant_s` at P gain 600, shorter for stiffer gains), speed-limited
  to the model's no-load speed; Present Current is the P term (P gain / 128 * error) clipped to Goal
  Current (current-based position mode) or Current Limit. Time is `time.monotonic()`, integrated
  whenever a packet arrives or the host inspects a servo. Return Delay Time is stored, not waited.

Fault injection for tests: `unplug()` / `replug()` (servos stop/start answering), `drop_next(n)` (the next
n status packets are not sent), `corrupt_next(n)` (the next n status packets have a bad CRC),
`set_hardware_error(id, bits)` (latched Hardware Error Status: Alert bit in every status packet, torque
off; REBOOT clears it). `freeze()` stops the model's clock so that values put in with `write_register`
stay exactly as written; `instruction_counts` counts what the host sent.

The bus keeps its own handle on the slave open, so a driver may close and reopen the port freely.
`close()` stops the thread and closes the pty.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import os
import select
import termios
import threading
import time
import tty
from collections import Counter
from collections.abc import Iterable
from types import TracebackType
from typing import Self

from retarget.errors import ConfigError
from teleop.dynamixel import control_table as ct
from teleop.dynamixel.protocol import (
    ALERT_BIT,
    BROADCAST_ID,
    HEADER,
    CorruptPacket,
    Instruction,
    Packet,
    PacketReader,
    StatusError,
    crc16,
    encode_status,
)

log = logging.getLogger(__name__)

#: termios speed constant -> bits per second, for the rates a Dynamixel supports.
_TERMIOS_SPEEDS: dict[int, int] = {
    getattr(termios, f"B{baud}"): baud for baud in ct.BAUD_RATE_CODES.values() if hasattr(termios, f"B{baud}")
}
_BAUD_CODE_OF: dict[int, int] = {baud: code for code, baud in ct.BAUD_RATE_CODES.items()}
_POSITION_MODES = (ct.MODE_POSITION, ct.MODE_EXTENDED_POSITION, ct.MODE_CURRENT_BASED_POSITION)
_REFERENCE_P_GAIN = 600.0
#: For each control-table byte, the registers (of `control_table.REGISTERS`) covering it.
_REGISTER_AT: list[tuple[ct.Register, ...]] = [
    tuple(r for r in ct.REGISTERS if r.address <= a < r.address + r.size) for a in range(ct.CONTROL_TABLE_SIZE)
]


def _registers_in(start: int, end: int) -> list[ct.Register]:
    """Registers overlapping bytes [start, end), each once, in address order."""
    found: list[ct.Register] = []
    for a in range(start, end):
        for reg in _REGISTER_AT[a]:
            if reg not in found:
                found.append(reg)
    return found


class EmulatedServo:
    """One X-series servo: a control table and a first-order position model. Not thread-safe by itself
    (the bus serialises access)."""

    def __init__(
        self,
        dxl_id: int,
        model: ct.ModelInfo,
        *,
        baudrate: int,
        position_ticks: int,
        time_constant_s: float,
    ) -> None:
        self.model = model
        self.time_constant_s = time_constant_s
        self.table = bytearray(ct.CONTROL_TABLE_SIZE)
        self.plugged = True
        self.position_ticks = float(position_ticks)  # continuous state behind Present Position
        self._set(ct.MODEL_NUMBER, model.model_number)
        self._set(ct.FIRMWARE_VERSION, 52)
        self._set(ct.ID, dxl_id)
        self._set(ct.BAUD_RATE, _BAUD_CODE_OF[baudrate])
        self._set(ct.RETURN_DELAY_TIME, 250)  # factory: 500 us (stored only)
        self._set(ct.OPERATING_MODE, ct.MODE_POSITION)
        self._set(ct.CURRENT_LIMIT, model.default_current_limit)
        self._set(ct.SHUTDOWN, 0b0011_0100)  # factory: overheating, electrical shock, overload
        self.reset_ram()

    def reset_ram(self) -> None:
        """Power-on RAM values (what a REBOOT restores): torque off, factory gains, goal = present."""
        self.table[ct.TORQUE_ENABLE.address :] = bytes(len(self.table) - ct.TORQUE_ENABLE.address)
        self._set(ct.STATUS_RETURN_LEVEL, 2)
        self._set(ct.POSITION_P_GAIN, 400)
        self._set(ct.POSITION_D_GAIN, 0)
        self._set(ct.POSITION_I_GAIN, 0)
        self._set(ct.GOAL_CURRENT, self.get(ct.CURRENT_LIMIT))
        self._set(ct.GOAL_POSITION, round(self.position_ticks))
        self._set(ct.PRESENT_TEMPERATURE, 30)
        self._publish(0.0, 0.0)

    @property
    def id(self) -> int:
        return self.table[ct.ID.address]

    @property
    def baudrate(self) -> int:
        return ct.BAUD_RATE_CODES.get(self.table[ct.BAUD_RATE.address], -1)

    @property
    def torque_on(self) -> bool:
        return self.table[ct.TORQUE_ENABLE.address] == 1

    @property
    def hardware_error(self) -> int:
        return self.table[ct.HARDWARE_ERROR_STATUS.address]

    def get(self, reg: ct.Register) -> int:
        return reg.decode(memoryview(self.table)[reg.address : reg.address + reg.size])

    def _set(self, reg: ct.Register, value: int) -> None:
        self.table[reg.address : reg.address + reg.size] = reg.encode(value)

    def set_hardware_error(self, bits: int) -> None:
        self._set(ct.HARDWARE_ERROR_STATUS, bits)
        if bits & self.get(ct.SHUTDOWN):
            self._set(ct.TORQUE_ENABLE, 0)

    def advance(self, dt: float) -> None:
        """Integrate the servo model over `dt` seconds."""
        if dt <= 0.0:
            return
        mode = self.get(ct.OPERATING_MODE)
        if not (self.torque_on and mode in _POSITION_MODES):
            self._publish(0.0, 0.0)
            return
        goal = float(self.get(ct.GOAL_POSITION))
        p_gain = max(self.get(ct.POSITION_P_GAIN), 1)
        tau = self.time_constant_s * _REFERENCE_P_GAIN / p_gain
        step = (goal - self.position_ticks) * (1.0 - math.exp(-dt / tau))
        max_step = self.model.no_load_rpm / 60.0 * ct.POSITION_TICKS_PER_REV * dt
        step = max(-max_step, min(max_step, step))
        self.position_ticks += step
        limit = self.get(ct.GOAL_CURRENT) if mode == ct.MODE_CURRENT_BASED_POSITION else self.get(ct.CURRENT_LIMIT)
        limit = abs(limit)
        current = max(-limit, min(limit, p_gain / 128.0 * (goal - self.position_ticks)))
        self._publish(step / dt, current)

    def _publish(self, velocity_ticks_s: float, current_ticks: float) -> None:
        """Write the model state into the Present registers."""
        rpm = velocity_ticks_s * 60.0 / ct.POSITION_TICKS_PER_REV
        self._set(ct.PRESENT_POSITION, round(self.position_ticks))
        self._set(ct.PRESENT_VELOCITY, round(rpm / ct.RPM_PER_VELOCITY_TICK))
        self._set(ct.PRESENT_CURRENT, round(current_ticks))
        self._set(ct.MOVING, int(abs(velocity_ticks_s) > 1.0))

    def check_write(self, address: int, data: bytes) -> int:
        """The StatusError a WRITE of `data` at `address` gets (0 if accepted), without applying it."""
        end = address + len(data)
        if not data or end > len(self.table):
            return StatusError.ACCESS
        for reg in _registers_in(address, end):
            if not reg.writable or (reg.eeprom and self.torque_on):
                return StatusError.ACCESS
            value = reg.decode(self._staged(reg, address, data))
            if reg is ct.OPERATING_MODE and value not in ct.OPERATING_MODES:
                return StatusError.DATA_RANGE
            if reg is ct.BAUD_RATE and value not in ct.BAUD_RATE_CODES:
                return StatusError.DATA_RANGE
            if reg is ct.GOAL_CURRENT and abs(value) > ct.CURRENT_LIMIT.decode(
                self._staged(ct.CURRENT_LIMIT, address, data)
            ):
                return StatusError.DATA_LIMIT
            if reg is ct.TORQUE_ENABLE and value not in (0, 1):
                return StatusError.DATA_RANGE
            if reg is ct.TORQUE_ENABLE and value == 1 and self.hardware_error:
                return StatusError.RESULT_FAIL
        return StatusError.NONE

    def _staged(self, reg: ct.Register, address: int, data: bytes) -> bytes:
        """The bytes `reg` would hold after writing `data` at `address`."""
        lo, hi = reg.address, reg.address + reg.size
        if address <= lo and hi <= address + len(data):
            return data[lo - address : hi - address]
        staged = bytearray(self.table[lo:hi])
        for a in range(max(lo, address), min(hi, address + len(data))):
            staged[a - lo] = data[a - address]
        return bytes(staged)

    def write(self, address: int, data: bytes) -> int:
        """Apply a WRITE if the servo accepts it; returns its StatusError."""
        error = self.check_write(address, data)
        if error == StatusError.NONE:
            self.table[address : address + len(data)] = data
            if not self.torque_on:
                self._publish(0.0, 0.0)
        return error

    def read(self, address: int, length: int) -> tuple[int, bytes]:
        if length <= 0 or address + length > len(self.table):
            return StatusError.ACCESS, b""
        return StatusError.NONE, bytes(self.table[address : address + length])

    def error_byte(self, error: int = 0) -> int:
        return error | (ALERT_BIT if self.hardware_error else 0)


class EmulatedDynamixelBus:
    """A chain of emulated X-series servos on a pty. Use as a context manager or call `close()`.

    `ids`: the servos on the chain (LEAP default 0..15); `model_number`: their Model Number (XC330-M288);
    `baudrate`: their Baud Rate; `position_ticks`: the initial Present Position (2048 = LEAP flat pose).
    """

    def __init__(
        self,
        ids: Iterable[int] = range(16),
        *,
        model_number: int = ct.XC330_M288.model_number,
        baudrate: int = 4_000_000,
        position_ticks: int = 2048,
        time_constant_s: float = 0.03,
    ) -> None:
        if baudrate not in _BAUD_CODE_OF:
            raise ConfigError(f"baudrate must be one of {sorted(_BAUD_CODE_OF)}, got {baudrate}")
        try:
            model = ct.model_info(model_number)
        except KeyError as e:
            raise ConfigError(e.args[0]) from None
        self._servos: dict[int, EmulatedServo] = {}
        for dxl_id in sorted(set(ids)):
            if not 0 <= dxl_id <= 252:
                raise ConfigError(f"servo IDs must be in 0..252, got {dxl_id}")
            self._servos[dxl_id] = EmulatedServo(
                dxl_id, model, baudrate=baudrate, position_ticks=position_ticks, time_constant_s=time_constant_s
            )
        self._lock = threading.RLock()
        self._reader = PacketReader()
        self._drop = 0
        self._corrupt = 0
        self._last_advance = time.monotonic()
        self._frozen = False
        #: Instructions received, by name (e.g. "SYNC_WRITE"), including corrupt ones ("CORRUPT").
        self.instruction_counts: Counter[str] = Counter()
        #: Status packets actually sent (after drops).
        self.status_packets_sent = 0

        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        speed = getattr(termios, f"B{baudrate}", None)
        if speed is not None:
            attrs = termios.tcgetattr(self._slave)
            attrs[4] = attrs[5] = speed
            termios.tcsetattr(self._slave, termios.TCSANOW, attrs)
        os.set_blocking(self._master, False)
        #: The device path a driver opens (the pty's slave side).
        self.port: str = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"dxl-emulator {self.port}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ host-side API (tests)

    @property
    def ids(self) -> tuple[int, ...]:
        with self._lock:
            return tuple(sorted(self._servos))

    def servo(self, dxl_id: int) -> EmulatedServo:
        """Direct access to one servo (hold no reference across threads; prefer the methods below)."""
        return self._servos[dxl_id]

    def read_register(self, dxl_id: int, reg: ct.Register) -> int:
        """A register's value as the servo holds it now (model advanced to now)."""
        with self._lock:
            self._advance()
            return self._servos[dxl_id].get(reg)

    def read_registers(self, reg: ct.Register) -> list[int]:
        """`read_register` for every servo, in ID order."""
        with self._lock:
            self._advance()
            return [self._servos[i].get(reg) for i in sorted(self._servos)]

    def write_register(self, dxl_id: int, reg: ct.Register, value: int) -> None:
        """Set a register from the outside, bypassing the servo's access rules (e.g. Present Position to
        emulate a finger pushed by hand)."""
        with self._lock:
            self._advance()
            servo = self._servos[dxl_id]
            if reg is ct.PRESENT_POSITION:
                servo.position_ticks = float(value)
            servo._set(reg, value)

    def freeze(self, frozen: bool = True) -> None:
        """Stop (or restart) the servo model's clock: Present registers then keep what `write_register`
        put there, for tests that need exact values."""
        with self._lock:
            self._advance()
            self._frozen = frozen

    def unplug(self, ids: Iterable[int] | None = None) -> None:
        """The given servos (all if None) stop answering, as if their cable were pulled."""
        with self._lock:
            for i in self._servos if ids is None else ids:
                self._servos[i].plugged = False

    def replug(self, ids: Iterable[int] | None = None) -> None:
        with self._lock:
            for i in self._servos if ids is None else ids:
                self._servos[i].plugged = True

    def drop_next(self, n: int) -> None:
        """Do not send the next `n` status packets."""
        with self._lock:
            self._drop = n

    def corrupt_next(self, n: int) -> None:
        """Send the next `n` status packets with a wrong CRC."""
        with self._lock:
            self._corrupt = n

    def set_hardware_error(self, dxl_id: int, bits: int) -> None:
        """Latch Hardware Error Status `bits` (see `control_table.HARDWARE_ERROR_BITS`) on one servo."""
        with self._lock:
            self._advance()
            self._servos[dxl_id].set_hardware_error(bits)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")
        self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()

    # ------------------------------------------------------------------ the bus thread

    def _run(self) -> None:
        while not self._closed:
            try:
                ready, _, _ = select.select([self._master, self._wake_r], [], [])
            except (OSError, ValueError):
                return
            if self._wake_r in ready:
                return
            try:
                data = os.read(self._master, 4096)
            except BlockingIOError:
                continue
            except OSError as e:  # EIO: nobody holds the slave (cannot happen while we hold it)
                if e.errno != errno.EIO:
                    return
                time.sleep(0.001)
                continue
            with self._lock:
                line_baud = self._line_baudrate()
                reply = bytearray()
                for packet in self._reader.feed(data):
                    try:
                        reply += self._handle(packet, line_baud)
                    except Exception:  # a bug here must not kill the bus silently
                        log.exception("emulator: failed to handle %r", packet)
                        self.instruction_counts["HANDLER_ERROR"] += 1
            if reply:
                with contextlib.suppress(OSError):  # buffer full (nobody reading) or closed: lost
                    os.write(self._master, reply)

    def _line_baudrate(self) -> int:
        try:
            return _TERMIOS_SPEEDS.get(termios.tcgetattr(self._slave)[5], -1)
        except termios.error:
            return -1

    def _advance(self) -> None:
        now = time.monotonic()
        dt = now - self._last_advance
        self._last_advance = now
        if self._frozen:
            return
        for servo in self._servos.values():
            servo.advance(dt)

    def _hearing(self, line_baud: int) -> dict[int, EmulatedServo]:
        """Servos that receive the host's bytes: plugged in and at the line's baud rate."""
        return {s.id: s for s in self._servos.values() if s.plugged and s.baudrate == line_baud}

    def _status(self, servo: EmulatedServo, error: int = 0, data: bytes = b"") -> bytes:
        return self._emit(encode_status(servo.id, servo.error_byte(error), data))

    def _emit(self, packet: bytes) -> bytes:
        """Apply drop/corrupt injection to one status packet."""
        if self._drop > 0:
            self._drop -= 1
            return b""
        if self._corrupt > 0:
            self._corrupt -= 1
            packet = packet[:-1] + bytes(((packet[-1] ^ 0x5A) & 0xFF,))
        self.status_packets_sent += 1
        return packet

    def _handle(self, packet: Packet | CorruptPacket, line_baud: int) -> bytes:
        self._advance()
        servos = self._hearing(line_baud)
        if isinstance(packet, CorruptPacket):
            self.instruction_counts["CORRUPT"] += 1
            target = servos.get(packet.id)
            return self._status(target, StatusError.CRC) if target is not None else b""
        try:
            inst = Instruction(packet.instruction)
        except ValueError:
            inst = None
        self.instruction_counts[inst.name if inst is not None else f"0x{packet.instruction:02x}"] += 1
        p = packet.params
        if inst is Instruction.PING:
            if packet.id == BROADCAST_ID:
                targets = list(servos.values())
            else:
                targets = [servos[packet.id]] if packet.id in servos else []
            return b"".join(
                self._status(s, 0, ct.MODEL_NUMBER.encode(s.model.model_number) + bytes((s.table[6],)))
                for s in sorted(targets, key=lambda s: s.id)
            )
        if inst in (Instruction.SYNC_WRITE, Instruction.SYNC_READ, Instruction.FAST_SYNC_READ):
            if packet.id != BROADCAST_ID or len(p) < 4:
                return b""
            address, length = p[0] | p[1] << 8, p[2] | p[3] << 8
            if inst is Instruction.SYNC_WRITE:
                for k in range(4, len(p) - length, length + 1):
                    target = servos.get(p[k])
                    if target is not None:
                        target.write(address, bytes(p[k + 1 : k + 1 + length]))
                return b""
            return self._sync_read(servos, address, length, list(p[4:]), fast=inst is Instruction.FAST_SYNC_READ)
        target = servos.get(packet.id)
        if target is None:  # broadcast of a unicast instruction, or nobody by that ID: silence
            if packet.id == BROADCAST_ID and inst is Instruction.WRITE and len(p) > 2:
                for s in servos.values():
                    s.write(p[0] | p[1] << 8, bytes(p[2:]))
            return b""
        level = target.table[ct.STATUS_RETURN_LEVEL.address]
        if inst is Instruction.READ:
            if len(p) != 4:
                return self._status(target, StatusError.DATA_LENGTH) if level >= 1 else b""
            error, data = target.read(p[0] | p[1] << 8, p[2] | p[3] << 8)
            return self._status(target, error, data) if level >= 1 else b""
        if inst is Instruction.WRITE:
            error = target.write(p[0] | p[1] << 8, bytes(p[2:])) if len(p) > 2 else StatusError.DATA_LENGTH
            return self._status(target, error) if level >= 2 else b""
        if inst is Instruction.REBOOT:
            reply = self._status(target) if level >= 2 else b""
            target.table[ct.HARDWARE_ERROR_STATUS.address] = 0
            target.reset_ram()
            return reply
        return self._status(target, StatusError.INSTRUCTION) if level >= 2 else b""

    def _sync_read(
        self, servos: dict[int, EmulatedServo], address: int, length: int, ids: list[int], *, fast: bool
    ) -> bytes:
        if not fast:
            out = bytearray()
            for dxl_id in ids:
                s = servos.get(dxl_id)
                if s is not None:
                    error, data = s.read(address, length)
                    out += self._status(s, error, data)
            return bytes(out)
        # Fast Sync Read: servos append their part to one packet in turn; a silent servo breaks the
        # chain, and the host gets a truncated packet (the SDK then reports a corrupt packet).
        size = 1 + len(ids) * (length + 4)
        packet = bytearray(HEADER)
        packet += bytes((BROADCAST_ID, size & 0xFF, size >> 8, Instruction.STATUS))
        for dxl_id in ids:
            s = servos.get(dxl_id)
            if s is None:
                break
            error, data = s.read(address, length)
            packet += bytes((s.error_byte(error), dxl_id))
            packet += data.ljust(length, b"\x00")
            crc = crc16(packet)
            packet += bytes((crc & 0xFF, crc >> 8))
        else:
            return self._emit(bytes(packet))
        return bytes(packet) if len(packet) > 8 else b""
