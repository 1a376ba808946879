"""SpaceMouse: the axes -> twist conversion, and the driver fed raw HID reports through pyspacemouse's decoder."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import pytest

pyspacemouse = pytest.importorskip("pyspacemouse")

from retarget.errors import ConfigError, InvalidInputError  # noqa: E402
from teleop.errors import DeviceConnectionError, NotConnectedError  # noqa: E402
from teleop.spacemouse import (  # noqa: E402
    SpaceMouseConfig,
    SpaceMouseDriver,
    apply_deadzone,
    axes_to_twist,
)
from teleop.spacemouse_standin import (  # noqa: E402
    RawHidReport,
    ScriptedSpaceMouse,
    SpaceMouseReport,
    encode_hid_reports,
    model_spec,
)


class FakeClock:
    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def unit(i: int, v: float = 1.0) -> np.ndarray:
    a = np.zeros(6)
    a[i] = v
    return a


def int16le(v: int) -> bytes:
    return int(v).to_bytes(2, "little", signed=True)


# -- axes_to_twist ------------------------------------------------------------------------------------------
def test_deadzone_gives_exact_zero_inside():
    cfg = SpaceMouseConfig(deadzone=0.1)
    for v in (0.0, 0.05, -0.05, 0.1, -0.1, 0.0999):
        for i in range(6):
            tw = axes_to_twist(unit(i, v), cfg)
            assert np.all(tw == 0.0), (i, v, tw)
            assert not np.signbit(tw).any()


def test_deadzone_is_continuous_at_the_edge_and_rescaled():
    dz = 0.1
    a = np.linspace(-1.0, 1.0, 2001)
    out = np.array([apply_deadzone(unit(0, v), dz)[0] for v in a])
    assert np.max(np.abs(np.diff(out))) <= (a[1] - a[0]) / (1 - dz) + 1e-12  # Lipschitz 1/(1-dz): no jump
    assert np.all(np.diff(out) >= 0)  # monotonic
    assert apply_deadzone(unit(0, dz + 1e-9), dz)[0] == pytest.approx(1e-9 / (1 - dz))
    assert apply_deadzone(unit(0, 0.55), dz)[0] == pytest.approx(0.5)
    assert apply_deadzone(unit(0, -0.55), dz)[0] == pytest.approx(-0.5)


def test_full_deflection_gives_max_speed_and_clips_beyond():
    cfg = SpaceMouseConfig(max_linear_speed_mps=0.1, max_angular_speed_radps=0.5)
    for i in range(3):
        assert np.linalg.norm(axes_to_twist(unit(i, 1.0), cfg)[:3]) == pytest.approx(0.1)
        assert np.linalg.norm(axes_to_twist(unit(i, 1.4), cfg)[:3]) == pytest.approx(0.1)  # raw can exceed 350
    for i in range(3, 6):
        tw = axes_to_twist(unit(i, -1.0), cfg)
        assert np.linalg.norm(tw[3:]) == pytest.approx(0.5)
        assert np.all(tw[:3] == 0.0)


def test_default_mapping_operator_behind_robot():
    cfg = SpaceMouseConfig(deadzone=0.0, max_linear_speed_mps=1.0, max_angular_speed_radps=1.0)
    # SpaceMouse frame (HID_Z_UP): +x right, +y away from the operator, +z up.
    np.testing.assert_allclose(axes_to_twist(unit(1), cfg), [1, 0, 0, 0, 0, 0])  # away -> base +x
    np.testing.assert_allclose(axes_to_twist(unit(0), cfg), [0, -1, 0, 0, 0, 0])  # right -> base -y
    np.testing.assert_allclose(axes_to_twist(unit(2), cfg), [0, 0, 1, 0, 0, 0])  # up -> up
    np.testing.assert_allclose(axes_to_twist(unit(5), cfg), [0, 0, 0, 0, 0, 1])  # ccw twist -> +wz
    np.testing.assert_allclose(axes_to_twist(unit(4), cfg), [0, 0, 0, 1, 0, 0])  # about sm +y = base +x
    np.testing.assert_allclose(axes_to_twist(unit(3), cfg), [0, 0, 0, 0, -1, 0])


def test_default_mapping_equals_pyspacemouse_ros_convention():
    """Our HID_Z_UP + R_base_spacemouse pipeline must agree with pyspacemouse's own ROS remap (X fwd, Y left)."""
    rng = np.random.default_rng(0)
    cfg = SpaceMouseConfig(deadzone=0.0, max_linear_speed_mps=1.0, max_angular_speed_radps=1.0)
    zup = model_spec("SpaceMouseCompact")
    hid = pyspacemouse.apply_axis_convention(zup, pyspacemouse.AxisConvention.HID)
    ros = pyspacemouse.apply_axis_convention(hid, pyspacemouse.AxisConvention.ROS)

    def decode(spec, reports):
        dev = pyspacemouse.SpaceMouseDevice(info=spec, device=ScriptedSpaceMouse(reports, clock=FakeClock()))
        dev.open()
        for _ in reports:
            state = dev.read()
        return [getattr(state, a) for a in pyspacemouse.AXIS_NAMES]

    for _ in range(5):
        counts = rng.integers(-350, 351, 6)
        reports = [RawHidReport(0.0, d) for d in encode_hid_reports(hid, list(counts / 350.0))]  # raw HID counts
        np.testing.assert_allclose(axes_to_twist(decode(zup, reports), cfg), decode(ros, reports), atol=1e-12)


def test_custom_rotation_and_invert_flags():
    ident = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    cfg = SpaceMouseConfig(deadzone=0.0, max_linear_speed_mps=1.0, max_angular_speed_radps=1.0, R_base_spacemouse=ident)
    a = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6])
    np.testing.assert_allclose(axes_to_twist(a, cfg), a)
    inv = SpaceMouseConfig(
        deadzone=0.0,
        max_linear_speed_mps=1.0,
        max_angular_speed_radps=1.0,
        R_base_spacemouse=ident,
        invert_axes=("y", "yaw"),
    )
    np.testing.assert_allclose(axes_to_twist(a, inv), a * [1, -1, 1, 1, 1, -1])
    facing = SpaceMouseConfig(
        deadzone=0.0, max_linear_speed_mps=1.0, R_base_spacemouse=((0, -1, 0), (1, 0, 0), (0, 0, 1))
    )
    np.testing.assert_allclose(axes_to_twist(unit(1), facing)[:3], [-1, 0, 0])  # away from operator = toward robot


def test_axes_to_twist_reuses_buffers_and_validates():
    cfg = SpaceMouseConfig()
    out, scratch = np.empty(6), np.empty(6)
    res = axes_to_twist(unit(1, 0.5), cfg, out=out, scratch=scratch)
    assert res is out
    with pytest.raises(InvalidInputError):
        axes_to_twist(np.zeros(5), cfg)
    with pytest.raises(InvalidInputError):
        axes_to_twist(unit(0, np.nan), cfg)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"deadzone": 1.0},
        {"deadzone": -0.1},
        {"max_linear_speed_mps": 0.0},
        {"max_angular_speed_radps": float("inf")},
        {"stale_after_s": 0.0},
        {"invert_axes": ("w",)},
        {"R_base_spacemouse": ((1, 0, 0), (0, 1, 0), (0, 0, -1))},  # reflection
        {"R_base_spacemouse": ((1, 0), (0, 1))},
        {"device_index": -1},
    ],
)
def test_config_rejects_bad_values(kwargs):
    with pytest.raises(ConfigError):
        SpaceMouseConfig(**kwargs)


def test_config_unknown_model_lists_close_match():
    with pytest.raises(ConfigError, match="SpaceMouseCompact"):
        SpaceMouseConfig(device_name="SpaceMouseCompakt")


def test_config_is_frozen_and_hashable():
    cfg = SpaceMouseConfig()
    with pytest.raises(AttributeError):
        cfg.deadzone = 0.2  # type: ignore[misc]
    assert hash(cfg) == hash(SpaceMouseConfig())
    assert cfg == SpaceMouseConfig()


# -- raw HID reports through pyspacemouse ---------------------------------------------------------------------
def test_encoder_matches_the_documented_byte_layout():
    spec = model_spec("SpaceMouseCompact")
    t, r, b = encode_hid_reports(spec, [1.0, 0.5, 0.0, 0.0, 0.0, -1.0], [False, True])
    # HID raw: +x right, +y toward the operator, +z down; our y=+0.5 (away) is raw y = -175.
    assert t == bytes([1]) + int16le(350) + int16le(-175) + int16le(0)
    assert r == bytes([2]) + int16le(0) + int16le(0) + int16le(350)  # yaw<0 (clockwise from above) = +HID Rz
    assert b == bytes([3, 0b10])
    wireless = encode_hid_reports(model_spec("SpaceMouseWireless"), [0.1, 0, 0, 0, 0, 0])
    assert len(wireless) == 1 and len(wireless[0]) == 13 and wireless[0][0] == 1


def make(schedule, model="SpaceMouseCompact", **cfg):
    clock = FakeClock()
    sm = ScriptedSpaceMouse(schedule, model=model, clock=clock)
    drv = SpaceMouseDriver(SpaceMouseConfig(**cfg), opener=sm, clock=clock)
    return clock, sm, drv


def test_hand_written_raw_reports_decode_to_base_twist():
    clock, sm, drv = make(
        [
            RawHidReport(0.01, bytes([1]) + int16le(350) + int16le(0) + int16le(0)),  # cap right
            RawHidReport(0.01, bytes([3, 0x02, 0x00])),  # RIGHT button
        ],
        deadzone=0.0,
    )
    with drv:
        assert drv.button_names == ("LEFT", "RIGHT")
        s0 = drv.read()
        assert np.all(s0.twist == 0.0) and s0.buttons == (False, False) and drv.last_receive_time is None
        clock.t = 0.02
        s = drv.read()
        np.testing.assert_allclose(s.twist, [0, -0.1, 0, 0, 0, 0])  # right -> base -y
        assert s.buttons == (False, True)
        assert s.t == 0.02 and drv.last_receive_time == 0.02 and sm.pending == 0
        clock.t = 0.03
        sm.extend([RawHidReport(0.03, bytes([1]) + int16le(0) + int16le(0) + int16le(350))])  # pushed down
        np.testing.assert_allclose(drv.read().twist, [0, 0, -0.1, 0, 0, 0])


@pytest.mark.parametrize("model", ["SpaceMouseCompact", "SpaceMouseWireless", "SpaceMouseProWireless", "SpacePilotPro"])
def test_scheduled_axes_round_trip_through_pyspacemouse(model):
    axes = (0.3, -0.6, 0.9, -0.2, 0.45, 1.0)
    clock, sm, drv = make([SpaceMouseReport(0.0, axes)], model=model, deadzone=0.0)
    with drv:
        clock.t = 0.01
        s = drv.read()
        np.testing.assert_allclose(drv.axes, axes, atol=0.5 / 350)
        np.testing.assert_allclose(s.twist, axes_to_twist(drv.axes, drv.config))
        assert len(s.buttons) == len(sm.spec.button_specs)


def test_read_drains_every_pending_report_newest_wins():
    sched = [SpaceMouseReport(0.001 * i, (0.0, i / 10, 0.0, 0.0, 0.0, 0.0)) for i in range(1, 11)]
    clock, sm, drv = make(sched, deadzone=0.0)
    with drv:
        clock.t = 1.0
        s = drv.read()
        assert sm.pending == 0 and sm.reports_sent == 20  # translation + rotation report each
        np.testing.assert_allclose(s.twist[0], 0.1)


def test_stale_state_gives_zero_twist_but_keeps_buttons():
    clock, _, drv = make([SpaceMouseReport(0.0, (0, 1, 0, 0, 0, 0), (True, False))], stale_after_s=0.1)
    with drv:
        clock.t = 0.05
        assert drv.read().twist[0] == pytest.approx(0.1)
        clock.t = 0.2
        s = drv.read()
        assert np.all(s.twist == 0.0) and s.buttons == (True, False)
        assert drv.last_axes_time == 0.05


def test_unplug_raises_connection_error_until_reconnect():
    clock, sm, drv = make([SpaceMouseReport(0.0, (0, 0.5, 0, 0, 0, 0))])
    drv.connect()
    clock.t = 0.01
    drv.read()
    sm.unplug()
    with pytest.raises(DeviceConnectionError, match="unplugged"):
        drv.read()
    with pytest.raises(DeviceConnectionError):
        drv.read()
    drv.disconnect()
    with pytest.raises(NotConnectedError):
        drv.read()


def test_read_before_connect_raises():
    _, _, drv = make([])
    with pytest.raises(NotConnectedError):
        drv.read()


# -- the real opener: pyspacemouse.open() over a fake hidapi enumeration --------------------------------------
class FakeEnumeration:
    devices: ClassVar[list] = []

    def __init__(self) -> None:
        pass

    def find(self, *args, **kwargs):
        return list(self.devices)


def test_no_device_raises_connection_error_with_udev_hint(monkeypatch):
    monkeypatch.setattr(pyspacemouse.api, "Enumeration", FakeEnumeration)
    monkeypatch.setattr(FakeEnumeration, "devices", [])
    with pytest.raises(DeviceConnectionError, match="udev"):
        SpaceMouseDriver().connect()


def test_missing_hidapi_raises_connection_error(monkeypatch):
    class NoHidapi:
        def __init__(self) -> None:
            raise AttributeError("function/symbol 'hid_enumerate' not found")

    monkeypatch.setattr(pyspacemouse.api, "Enumeration", NoHidapi)
    with pytest.raises(DeviceConnectionError, match="hidapi"):
        SpaceMouseDriver().connect()


def test_real_opener_runs_pyspacemouse_open(monkeypatch, capsys):
    clock = FakeClock()
    sm = ScriptedSpaceMouse([SpaceMouseReport(0.0, (0, 0, 1, 0, 0, 0))], model="SpaceMouseWireless", clock=clock)
    monkeypatch.setattr(pyspacemouse.api, "Enumeration", FakeEnumeration)
    monkeypatch.setattr(FakeEnumeration, "devices", [sm])
    with pytest.raises(DeviceConnectionError, match="#1"):
        SpaceMouseDriver(SpaceMouseConfig(device_index=1)).connect()
    with SpaceMouseDriver(SpaceMouseConfig(deadzone=0.0), clock=clock) as drv:
        clock.t = 0.01
        np.testing.assert_allclose(drv.read().twist, [0, 0, 0.1, 0, 0, 0])
        assert drv.button_names == ("LEFT", "RIGHT")
    assert capsys.readouterr().out == ""  # pyspacemouse's "found" print is captured into the log


# -- reconnecting: the stand-in answers as the real opener does ------------------------------------------------
@pytest.mark.parametrize("opener", ["standin", "real"])
def test_reconnect_after_unplug_is_a_typed_error_then_works_after_replug(monkeypatch, opener):
    clock = FakeClock()
    sm = ScriptedSpaceMouse([SpaceMouseReport(0.0, (0, 0, 1, 0, 0, 0))], clock=clock)
    if opener == "real":  # pyspacemouse.open() finding the stand-in through a fake hidapi enumeration
        monkeypatch.setattr(pyspacemouse.api, "Enumeration", FakeEnumeration)
        monkeypatch.setattr(FakeEnumeration, "devices", [sm])
        drv = SpaceMouseDriver(SpaceMouseConfig(deadzone=0.0), clock=clock)
    else:
        drv = SpaceMouseDriver(SpaceMouseConfig(deadzone=0.0), opener=sm, clock=clock)
    drv.connect()
    drv.connect()  # (twice: already connected, nothing happens)
    clock.t = 0.01
    np.testing.assert_allclose(drv.read().twist, [0, 0, 0.1, 0, 0, 0])
    drv.disconnect()
    drv.connect()  # connect after disconnect: the same device opens again
    assert drv.read().t == clock.t
    sm.unplug()
    with pytest.raises(DeviceConnectionError, match="unplugged"):
        drv.read()
    drv.disconnect()
    with pytest.raises(DeviceConnectionError, match=r"cannot open .*Failed to open device.*udev"):
        drv.connect()
    assert not drv.connected
    sm.replug()
    sm.extend([SpaceMouseReport(0.0, (0, 0, -1, 0, 0, 0))])  # (times from the new open)
    with drv:
        clock.t += 0.01
        np.testing.assert_allclose(drv.read().twist, [0, 0, -0.1, 0, 0, 0])


def test_a_standin_open_by_another_driver_is_a_typed_error():
    _, sm, first = make([])
    with first:
        with pytest.raises(DeviceConnectionError, match="already open"):
            SpaceMouseDriver(opener=sm).connect()
        first.read()  # the first one is unaffected
