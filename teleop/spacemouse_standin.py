"""A SpaceMouse stand-in at the raw HID level: scheduled axis/button reports are encoded into the bytes the real
device sends and fed, through a fake easyhid device, into pyspacemouse's own `SpaceMouseDevice`, so its
report-id dispatch, int16 decoding, per-model byte layout, `axis_scale`, axis-convention remap and callbacks
all run unchanged below `SpaceMouseDriver`.

What is *not* exercised: `pyspacemouse.open()`'s enumeration through hidapi (it instantiates
`easyhid.Enumeration` internally with no injection point); `ScriptedSpaceMouse` builds the `SpaceMouseDevice`
the way `open()` does after it found the device (spec from `devices.toml` + `apply_axis_convention(HID_Z_UP)`,
`configure(callbacks)`, `open()`, `set_nonblocking(True)`).

Raw report layouts (pyspacemouse `devices.toml`, little-endian int16, 350 counts = full scale):
- SpaceNavigator / SpaceMouseCompact / SpaceMouseUSB / SpaceMousePro (wired, 046d) / SpaceExplorer / SpacePilot:
  id 1 = translation `[1, xL, xH, yL, yH, zL, zH]`, id 2 = rotation `[2, rxL, rxH, ryL, ryH, rzL, rzH]`,
  id 3 = buttons bitmask `[3, b0..7, b8..15, ...]`.
- SpaceMouseWireless(New) / SpaceMouseProWireless / Enterprise / UniversalReceiver: one 13-byte id 1 report with
  all six axes `[1, x, y, z, rx, ry, rz]` (int16 each), id 3 = buttons.
Raw HID axes: +x right, +y toward the operator, +z down (pushing the cap down is +z).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from retarget.errors import ConfigError, InvalidInputError
from teleop.errors import DeviceConnectionError
from teleop.spacemouse import _HIDRAW_HINT, AXIS_NAMES, ReportCallback, SpaceMouseBackend, SpaceMouseConfig

if TYPE_CHECKING:
    from pyspacemouse import DeviceInfo


@dataclass(frozen=True)
class SpaceMouseReport:
    """One scheduled device update. `t` [s] after the stand-in was opened; `axes` (6,) [x, y, z, roll, pitch,
    yaw] in [-1, 1] in pyspacemouse's HID_Z_UP frame (what `pyspacemouse` will decode, up to 1/350 quantisation);
    `buttons` in the model's button order, or None to send no button report."""

    t: float
    axes: tuple[float, ...] = (0.0,) * 6
    buttons: tuple[bool, ...] | None = None


@dataclass(frozen=True)
class RawHidReport:
    """One raw HID input report, report id first, exactly as hidraw delivers it; `t` [s] after open."""

    t: float
    data: bytes


def model_spec(model: str) -> DeviceInfo:
    """pyspacemouse's spec for `model`, remapped to the HID_Z_UP convention the driver opens with."""
    import pyspacemouse

    specs = pyspacemouse.get_device_specs()
    if model not in specs:
        raise ConfigError(f"unknown pyspacemouse model {model!r}; supported: {list(specs)}")
    return pyspacemouse.apply_axis_convention(specs[model], pyspacemouse.AxisConvention.HID_Z_UP)


def encode_hid_reports(spec: DeviceInfo, axes: Sequence[float], buttons: Sequence[bool] | None = None) -> list[bytes]:
    """The raw HID reports that make pyspacemouse's decoder (with `spec`) produce `axes` and `buttons`: the exact
    inverse of `SpaceMouseDevice._process` (value = scale * int16 / axis_scale). One report per axis channel in
    channel order, then the button report(s) when `buttons` is given."""
    if len(axes) != 6:
        raise InvalidInputError(f"axes must have 6 values {list(AXIS_NAMES)}, got {len(axes)}")
    channels: dict[int, bytearray] = {}
    for axis, value in zip(AXIS_NAMES, axes, strict=True):
        a = spec.mappings[axis]
        raw = round(float(value) * spec.axis_scale * a.scale)  # scale is +-1, so * equals /
        raw = max(-32768, min(32767, raw))
        report = channels.setdefault(a.channel, bytearray([a.channel]))
        need = max(a.byte1, a.byte2) + 1
        if len(report) < need:
            report.extend(bytes(need - len(report)))
        u = raw & 0xFFFF
        report[a.byte1] = u & 0xFF
        report[a.byte2] = u >> 8
    out = [bytes(channels[c]) for c in sorted(channels)]
    if buttons is not None:
        if len(buttons) != len(spec.button_specs):
            raise InvalidInputError(
                f"{spec.name} has {len(spec.button_specs)} buttons {list(spec.button_names)}, got {len(buttons)}"
            )
        bchannels: dict[int, bytearray] = {}
        for b, pressed in zip(spec.button_specs, buttons, strict=True):
            report = bchannels.setdefault(b.channel, bytearray([b.channel]))
            if len(report) < b.byte + 1:
                report.extend(bytes(b.byte + 1 - len(report)))
            if pressed:
                report[b.byte] |= 1 << b.bit
        out.extend(bytes(bchannels[c]) for c in sorted(bchannels))
    return out


class ScriptedSpaceMouse:
    """A fake easyhid device playing a schedule of reports, and the `SpaceMouseOpener` that puts pyspacemouse's
    real `SpaceMouseDevice` on top of it: `SpaceMouseDriver(config, opener=ScriptedSpaceMouse(schedule))`.

    A report is readable once `clock() - t_open >= report.t`; each `read(size)` returns one report truncated /
    zero-padded to `size` bytes (as easyhid does), or an empty bytearray when none is due. `unplug()` makes
    every later read raise `easyhid.HIDException`, as hidapi does when the device goes away, and opening it
    fail until `replug()`. As an opener it fails as `open_pyspacemouse` does, with `DeviceConnectionError`; one
    stand-in is one open device, so a second driver cannot open it while the first has it (on hidraw the real
    device would serve both).
    """

    vendor_id: int
    product_id: int

    def __init__(
        self,
        schedule: Iterable[SpaceMouseReport | RawHidReport] = (),
        *,
        model: str = "SpaceMouseCompact",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.model = model
        self.spec = model_spec(model)
        self.vendor_id = self.spec.vendor_id
        self.product_id = self.spec.product_id
        self.path = b"/dev/hidraw-scripted"
        self.product_string = f"{model} (scripted)"
        self.manufacturer_string = "whirl stand-in"
        self.release_number = 0
        self.serial_number = ""
        self._clock = clock
        self._pending: deque[tuple[float, bytes]] = deque()
        self._t_open: float | None = None
        self._is_open = False
        self._unplugged = False
        self.reports_sent = 0
        self.extend(schedule)

    # -- scripting ------------------------------------------------------------------------------------------
    def extend(self, schedule: Iterable[SpaceMouseReport | RawHidReport]) -> None:
        """Append reports (times must not decrease, also across calls)."""
        last = self._pending[-1][0] if self._pending else float("-inf")
        for item in schedule:
            if item.t < last:
                raise InvalidInputError(f"schedule times must not decrease: {item.t} after {last}")
            last = item.t
            if isinstance(item, RawHidReport):
                self._pending.append((item.t, bytes(item.data)))
            else:
                for data in encode_hid_reports(self.spec, item.axes, item.buttons):
                    self._pending.append((item.t, data))

    def unplug(self) -> None:
        self._unplugged = True

    def replug(self) -> None:
        """The device is back: it opens again (a driver that lost it must `disconnect()` and `connect()`)."""
        self._unplugged = False

    @property
    def opened_at(self) -> float | None:
        """`clock()` when the device was opened: schedule times are relative to it (None before)."""
        return self._t_open

    @property
    def pending(self) -> int:
        return len(self._pending)

    # -- SpaceMouseOpener -----------------------------------------------------------------------------------
    def __call__(
        self, config: SpaceMouseConfig, on_report: ReportCallback, on_axes: ReportCallback
    ) -> SpaceMouseBackend:
        import pyspacemouse

        mouse = pyspacemouse.SpaceMouseDevice(info=self.spec, device=self)
        mouse.configure(callback=on_report, dof_callback=on_axes)
        held = self._is_open
        try:
            mouse.open()
        except RuntimeError as exc:  # pyspacemouse's wrap of easyhid's HIDException (open_pyspacemouse's case)
            why = f"{exc} ({exc.__cause__})" if exc.__cause__ is not None else str(exc)
            hint = "another driver has this stand-in open: disconnect it first" if held else _HIDRAW_HINT
            raise DeviceConnectionError(f"cannot open {self.product_string}: {why}. {hint}") from exc
        self.set_nonblocking(True)
        return mouse

    # -- the easyhid.Device surface pyspacemouse touches ----------------------------------------------------
    def open(self) -> None:
        from easyhid import HIDException

        if self._is_open:
            raise HIDException("Failed to open device: HIDDevice already open")
        if self._unplugged:
            raise HIDException("Failed to open device")
        self._is_open = True
        self._t_open = self._clock()

    def close(self) -> None:
        self._is_open = False

    def set_nonblocking(self, enable_nonblocking: bool) -> None:
        if not isinstance(enable_nonblocking, bool):
            raise TypeError
        if not enable_nonblocking:
            raise ConfigError("ScriptedSpaceMouse only models non-blocking reads")

    def write(self, data: bytes, report_id: int = 0) -> int:  # LED output report: accepted and ignored
        return len(data)

    def read(self, size: int = 64, timeout: int | None = None) -> bytearray:
        from easyhid import HIDException

        if not self._is_open:
            raise HIDException("HIDDevice not open")
        if self._unplugged:
            raise HIDException("Failed to read from HID device: -1")
        assert self._t_open is not None
        if not self._pending or self._pending[0][0] > self._clock() - self._t_open:
            return bytearray()
        _, data = self._pending.popleft()
        self.reports_sent += 1
        return bytearray(data[:size].ljust(size, b"\x00"))
