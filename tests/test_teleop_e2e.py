"""End to end: the simulator and the stand-in devices through the real drivers, the mux and the loop."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from retarget.convention import Q_MAX, Q_MIN
from retarget.errors import ConfigError
from teleop.devices import DevicesConfig
from teleop.episode import Outcome
from teleop.errors import DeviceConnectionError
from teleop.franka import FrankyArm
from teleop.loop import LoopConfig
from teleop.scripted_operator import OperatorSchedule
from teleop.sink import ListSink
from tools.cli import main
from tools.teleop_run import TeleopRunConfig, run_teleop


def test_scripted_run_takes_over_and_labels() -> None:
    sink = ListSink()
    schedule = OperatorSchedule(first_s=0.5, every_s=1.5, hold_s=0.6)
    report = run_teleop(TeleopRunConfig(scripted=True, duration_s=3.0, schedule=schedule), sink)
    assert report.stopped_by == "duration"
    assert report.takeovers == 2
    # The stand-in glove stream arrived over ZeroMQ (most ticks carry a fresh sample; a busy machine delays some).
    assert report.timing["glove_samples_commanded"] > 0.5 * report.timing["ticks"]
    labels = np.array([tr.label for tr in sink.transitions])
    assert 0 < labels.sum() < len(labels)
    kinds = [e.kind for e in sink.events]
    assert kinds.count("takeover") == 2 and kinds.count("release") == 2 and kinds.count("rebase") == 2
    # At each rebase the hand command is the measured hand pose: no jump.
    for ev in (e for e in sink.events if e.kind == "rebase"):
        q = next(q for t, q in sink.hand_commands if t >= ev.t)
        assert ev.q_hand is not None
        np.testing.assert_allclose(q, np.clip(ev.q_hand, Q_MIN, Q_MAX), atol=1e-12)
    # While the human drives, the stored action is the operator's (it moves with the SpaceMouse push,
    # forward then back), and the policy's own action is kept apart.
    human = [tr for tr in sink.transitions if tr.label == 1]
    assert all(tr.policy_action is not None for tr in human)
    assert any(not np.allclose(tr.action, tr.policy_action) for tr in human)


def test_horizon_override_ends_episodes() -> None:
    """`TeleopRunConfig.horizon` (CLI --horizon) replaces the task's episode length: 10 steps = 0.5 s."""
    sink = ListSink()
    report = run_teleop(TeleopRunConfig(scripted=True, duration_s=1.6, horizon=10), sink)
    ends = [e[3] for e in sink.episodes if e[0] == "end"]
    assert len(ends) >= 3 and set(ends[:-1]) == {Outcome.TIMEOUT.value}, ends
    assert ends[-1] in (Outcome.TIMEOUT.value, Outcome.ABORTED.value)  # the run's end cut the last one short
    steps = np.bincount([tr.episode for tr in sink.transitions])
    assert list(steps[:-1]) == [10] * (len(steps) - 1) and 0 < steps[-1] <= 10, steps
    assert [tr.truncated for tr in sink.transitions if tr.episode == 0] == [False] * 9 + [True]
    assert report.outcomes["timeout"] == ends.count(Outcome.TIMEOUT.value)
    for bad in (0, -5):
        with pytest.raises(ConfigError, match="horizon must be >= 1"):
            TeleopRunConfig(horizon=bad)
        with pytest.raises(ConfigError, match="horizon must be >= 1"):
            LoopConfig(horizon=bad)


def test_cli_teleop_and_bench_loop(tmp_path, capsys) -> None:
    assert main(["teleop", "--scripted", "--duration", "1.5", "--json", str(tmp_path / "t.json")]) == 0
    out = capsys.readouterr().out
    assert "period error" in out and "takeovers" in out
    timing = json.loads((tmp_path / "t.json").read_text())
    assert timing["ticks"] + timing["skipped_deadlines"] >= 170  # 1.5 s at 120 Hz, skipped ones counted
    assert (
        main(
            [
                "bench",
                "loop",
                "--duration",
                "1.0",
                "--bare",
                "0",
                "--json",
                str(tmp_path / "b.json"),
                "--save",
                str(tmp_path / "base.json"),
            ]
        )
        == 0
    )
    res = json.loads((tmp_path / "b.json").read_text())
    for key in (
        "period_error_ms_p50",
        "period_error_ms_p99",
        "overruns",
        "glove_to_command_ms_p50",
        "glove_to_command_ms_p99",
    ):
        assert key in res["loop"]
    # (a baseline compares with a run of the same settings only: another --duration is refused)
    assert main(["bench", "loop", "--duration", "1.0", "--bare", "0", "--compare", str(tmp_path / "base.json")]) == 0
    assert "comparison" in capsys.readouterr().out
    assert main(["bench", "loop", "--duration", "0.5", "--bare", "0", "--compare", str(tmp_path / "base.json")]) == 2
    assert "was measured with --duration 1, this run with --duration 0.5" in capsys.readouterr().err


def test_record_on_start_needs_ui_and_record(tmp_path, capsys) -> None:
    """--record-on-start is a UI recording's switch: alone, or with --record but no --ui, it is refused before the
    loop starts (it was ignored)."""
    for extra in ([], ["--record", str(tmp_path)], ["--ui"]):
        assert main(["teleop", "--record-on-start", "--duration", "0.5", *extra]) == 2
        assert "--record-on-start is for --ui --record DIR" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_scripted_needs_stand_ins() -> None:
    with pytest.raises(ConfigError, match="stand-in"):
        TeleopRunConfig(scripted=True, devices=DevicesConfig(pedal="real"))
    with pytest.raises(ConfigError, match="robot must be one of"):
        DevicesConfig(robot="mars")  # type: ignore[arg-type]


def test_franka_without_franky_is_a_connection_error() -> None:
    try:
        import franky  # noqa: F401

        pytest.skip("franky is installed")
    except ImportError:
        pass
    with pytest.raises(DeviceConnectionError, match="franky is not installed"):
        FrankyArm().connect()


def test_real_robot_path_on_the_emulated_hand_bus() -> None:
    """`--robot real` with the LEAP Hand on an emulated Dynamixel bus: the hand connects through the real
    driver, the arm (franky, not installable here) fails, and the hand is released again."""
    from contextlib import ExitStack

    from teleop.devices import open_devices
    from teleop.dynamixel.emulator import EmulatedDynamixelBus

    with EmulatedDynamixelBus() as bus, ExitStack() as stack:
        try:
            import franky  # noqa: F401

            pytest.skip("franky is installed: this would try to reach a robot")
        except ImportError:
            pass
        with pytest.raises(DeviceConnectionError, match="franky"):
            open_devices(DevicesConfig(robot="real", hand_port=bus.port), stack)
        assert bus.instruction_counts["PING"] == 16 and bus.instruction_counts["WRITE"] > 16  # configured
        from teleop.dynamixel import control_table as ct

        # Torque released on the way out (a broadcast write without answers: wait for the bus to process it).
        deadline = time.monotonic() + 2.0
        while any(bus.read_registers(ct.TORQUE_ENABLE)) and time.monotonic() < deadline:
            time.sleep(0.005)
        assert not any(bus.read_registers(ct.TORQUE_ENABLE))
