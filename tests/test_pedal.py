"""Foot pedal: EvdevPedal's event processing fed real evdev.InputEvent objects by the injected stand-in."""

from __future__ import annotations

import itertools

import pytest

pytest.importorskip("evdev")

from retarget.errors import ConfigError, InvalidInputError
from teleop.errors import DeviceConnectionError, NotConnectedError
from teleop.pedal import EvdevPedal, PedalConfig, key_code
from teleop.pedal_standin import InjectedInputDevice


class FakeClock:
    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def make(mode="momentary", offset=0.0, **cfg):
    clock = FakeClock()
    dev = InjectedInputDevice(clock=clock, event_clock_offset_s=offset)
    pedal = EvdevPedal(PedalConfig(mode=mode, **cfg), device=dev, clock=clock)
    return clock, dev, pedal


def run(clock, pedal, t0, t1, dt=0.01):
    """Read at dt steps from t0 to t1 like a 100 Hz loop; return the states."""
    out = []
    n = round((t1 - t0) / dt)
    for i in range(n + 1):
        clock.t = t0 + i * dt
        out.append(pedal.read())
    return out


@pytest.mark.parametrize("offset", [0.0, 1.7e9])  # host-clock or CLOCK_REALTIME-like event timestamps
def test_momentary_engaged_while_pressed(offset):
    clock, dev, pedal = make("momentary", offset)
    with pedal:
        assert dev.grabbed
        dev.press(0.1)
        dev.release(0.5)
        states = run(clock, pedal, 0.0, 1.0)
        pressed_at = [s.t for s in states if s.pressed]
        assert pressed_at[0] == pytest.approx(0.12, abs=0.011)  # accepted 20 ms (+ <= one read) after press
        assert pressed_at[-1] == pytest.approx(0.51, abs=0.011)
        assert all(s.engaged == s.pressed for s in states)
        assert states[-1].presses == 1 and not states[-1].pressed
    assert dev.closed and not dev.grabbed


def test_toggle_flips_on_each_press():
    clock, dev, pedal = make("toggle")
    with pedal:
        dev.tap(0.1, 0.1)
        dev.tap(0.1, 0.5)
        s = run(clock, pedal, 0.0, 0.35)[-1]
        assert (s.pressed, s.engaged, s.presses) == (False, True, 1)
        s = run(clock, pedal, 0.36, 1.0)[-1]
        assert (s.pressed, s.engaged, s.presses) == (False, False, 2)


def test_bounce_burst_counts_one_press():
    clock, dev, pedal = make("toggle")
    with pedal:
        dev.press(0.1, bounces=4, bounce_interval_s=0.002)
        dev.release(0.6, bounces=3, bounce_interval_s=0.003)
        states = run(clock, pedal, 0.0, 1.0, dt=0.001)  # reads inside the burst too
        assert states[-1].presses == 1 and states[-1].engaged
        assert sum(1 for a, b in itertools.pairwise(states) if b.pressed != a.pressed) == 2


def test_release_in_the_instant_of_a_bouncing_press_ends_up():
    """A release asked for while the press still bounces (the simulated operator pressed on the tick an episode
    ended, and let go at its end) starts once the press settled, so the pedal ends up, not stuck down."""
    clock, dev, pedal = make("momentary")
    with pedal:
        settled = dev.press(0.1, bounces=2)
        assert dev.release(0.1, bounces=1) == pytest.approx(settled + 0.004)
        clock.t = 0.5
        s = pedal.read()
        assert dev.active_keys() == [] and not s.pressed and not s.engaged
        dev.press(0.6)  # edges after a settled one keep their times
        assert dev.release(0.7) == 0.7


def test_release_stamped_just_before_the_press_ends_up():
    """The simulated operator presses at the loop's tick time and, when that tick ends the episode, lets go at
    the simulator's clock, up to a physics step behind it (`SimRig.advance` stops at or before the tick). The
    release starts after the press settled, so the pedal ends up. (It stayed down for the rest of a training
    run: the drawer ladder's residual_rl seed 7, 11 episodes of 450 steps with nobody driving.)"""
    clock, dev, pedal = make("momentary")
    with pedal:
        settled = dev.press(0.1, bounces=2)
        assert dev.release(0.1 - 0.0015, bounces=1) == pytest.approx(settled + 0.004)
        clock.t = 0.5
        s = pedal.read()
        assert dev.active_keys() == [] and not s.pressed and not s.engaged


def test_bounce_burst_drained_in_one_read_counts_one_press():
    clock, dev, pedal = make("toggle")
    with pedal:
        dev.press(0.1, bounces=5)
        clock.t = 0.3
        pedal.read()  # drains the whole burst; may wait for a later read to be sure the level held
        clock.t = 0.35
        s = pedal.read()
        assert s.pressed and s.presses == 1 and s.engaged


def test_glitch_shorter_than_debounce_is_ignored():
    clock, dev, pedal = make("toggle", debounce_s=0.02)
    with pedal:
        dev.tap(0.01, 0.1)  # 10 ms press
        states = run(clock, pedal, 0.0, 0.5, dt=0.001)
        assert not any(s.pressed for s in states) and states[-1].presses == 0


def test_repeat_events_are_ignored():
    clock, dev, pedal = make("toggle")
    with pedal:
        dev.press(0.1)
        for i in range(10):
            dev.repeat(0.35 + 0.033 * i)
        dev.release(0.8)
        s = run(clock, pedal, 0.0, 1.0)[-1]
        assert (s.presses, s.engaged, s.pressed) == (1, True, False)
        assert pedal.repeats_ignored == 10


def test_other_keys_are_ignored():
    clock, dev, pedal = make("momentary")
    with pedal:
        dev.tap(0.2, 0.1, key="KEY_A")
        assert not any(s.pressed for s in run(clock, pedal, 0.0, 0.5))
        assert pedal.read().presses == 0


def test_configurable_key():
    clock = FakeClock()
    dev = InjectedInputDevice(key="KEY_F13", extra_keys=(), clock=clock)
    with EvdevPedal(PedalConfig(key="f13"), device=dev, clock=clock) as pedal:
        assert pedal.config.key == "KEY_F13"
        dev.press(0.0)
        assert run(clock, pedal, 0.0, 0.1)[-1].pressed


def test_syn_dropped_resyncs_from_active_keys():
    clock, dev, pedal = make("momentary")
    with pedal:
        dev.press(0.1)
        assert run(clock, pedal, 0.0, 0.3)[-1].pressed
        dev.release(0.4)
        dev.overflow(0.41)  # the release event is lost in the overrun
        s = run(clock, pedal, 0.31, 0.6)[-1]
        assert not s.pressed and s.presses == 1


def test_pressed_at_connect_is_not_a_press():
    clock, dev, pedal = make("toggle")
    dev.press(0.0)
    clock.t = 0.05
    with pedal:
        s = pedal.read()
        assert (s.pressed, s.engaged, s.presses) == (True, False, 0)
        dev.release(0.1)
        dev.press(0.3)
        s = run(clock, pedal, 0.06, 0.5)[-1]
        assert (s.pressed, s.engaged, s.presses) == (True, True, 1)


def test_unplug_raises_connection_error():
    clock, dev, pedal = make("momentary")
    pedal.connect()
    dev.press(0.1)
    run(clock, pedal, 0.0, 0.2)
    dev.unplug(0.25)
    clock.t = 0.3
    with pytest.raises(DeviceConnectionError, match="unplugged"):
        pedal.read()
    with pytest.raises(DeviceConnectionError):
        pedal.read()
    pedal.disconnect()  # ungrab fails on the dead device; disconnect still closes it
    assert dev.closed


def test_grab_false_does_not_grab():
    _, dev, pedal = make(grab=False)
    with pedal:
        assert not dev.grabbed


def test_device_without_the_key_is_rejected():
    clock = FakeClock()
    dev = InjectedInputDevice(key="KEY_A", extra_keys=(), clock=clock)
    with pytest.raises(DeviceConnectionError, match="KEY_B"):
        EvdevPedal(PedalConfig(key="KEY_B"), device=dev, clock=clock).connect()
    assert dev.closed


def test_read_before_connect_raises():
    _, _, pedal = make()
    with pytest.raises(NotConnectedError):
        pedal.read()


def test_bad_key_name_lists_close_matches():
    with pytest.raises(ConfigError, match="KEY_ENTER"):
        PedalConfig(key="KEY_ENTR")
    with pytest.raises(ConfigError):
        PedalConfig(key="")
    assert key_code("b") == key_code("KEY_B")


@pytest.mark.parametrize(
    "kwargs",
    [{"mode": "hold"}, {"debounce_s": -0.01}, {"debounce_s": 1.0}, {"device_path": None, "device_name": None}],
)
def test_config_rejects_bad_values(kwargs):
    with pytest.raises(ConfigError):
        PedalConfig(**kwargs)


def test_missing_device_path_raises_connection_error(tmp_path):
    with pytest.raises(DeviceConnectionError, match="does not exist"):
        EvdevPedal(PedalConfig(device_path=str(tmp_path / "no-such-event-kbd"))).connect()


def test_no_matching_device_by_name_raises_with_permission_hint(monkeypatch):
    import evdev

    monkeypatch.setattr(evdev, "list_devices", lambda *a, **k: [])
    with pytest.raises(DeviceConnectionError, match="input"):
        EvdevPedal(PedalConfig(device_name="FootSwitch")).connect()


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda d: d.press(float("nan")), "finite time"),
        (lambda d: d.tap(float("inf"), 0.0), "finite time"),
        (lambda d: d.key_event(1, float("nan")), "finite time"),
        (lambda d: d.press(0.0, bounces=-1), "bounces must be >= 0"),
        (lambda d: d.release(0.0, bounces=2, bounce_interval_s=0.0), "bounce_interval_s a finite time > 0"),
    ],
)
def test_standin_scripting_refuses_times_that_never_come_due(call, match):
    dev = InjectedInputDevice(clock=FakeClock())
    with pytest.raises(InvalidInputError, match=match):
        call(dev)
    assert dev.pending == 0  # nothing half-queued
