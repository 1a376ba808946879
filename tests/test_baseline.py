"""Bench baselines: --save / --compare on every bench, a bad baseline refused before the bench runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from retarget.errors import WhirlError
from tools import teleop_run as T
from tools.baseline import machine_note, read_baseline, save_baseline
from tools.cli import main
from tools.train import compare_bench


def _never(*args, **kwargs):  # type: ignore[no-untyped-def]
    raise AssertionError("the bench ran before its baseline was checked")


@pytest.mark.parametrize(
    ("bench", "module", "fn"),
    [
        ("loop", "tools.teleop_run", "bench_loop"),
        ("learner", "tools.train", "bench_learner"),
        ("record", "tools.bench_record", "run"),
        ("ui", "tools.bench_ui", "run"),
        ("retarget", "tools.bench_retarget", "run"),
    ],
)
def test_a_bad_baseline_is_refused_before_the_bench_runs(
    bench: str, module: str, fn: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    import importlib

    monkeypatch.setattr(importlib.import_module(module), fn, _never)
    cases = {
        "missing.json": "no baseline to compare with at",
        "cut.json": "is not a readable JSON baseline (JSONDecodeError",
        "foreign.json": f"is not a `whirl bench {bench}` result (no ",
        "list.json": f"is not a `whirl bench {bench}` result",
    }
    (tmp_path / "cut.json").write_text('{"loop": {"ticks": 3')
    (tmp_path / "foreign.json").write_text('{"something": 1}')
    (tmp_path / "list.json").write_text("[1, 2]")
    for name, message in cases.items():
        assert main(["bench", bench, "--compare", str(tmp_path / name)]) == 2
        err = capsys.readouterr().err
        assert message in err and name in err and f"whirl bench {bench} --save" in err, err


def test_the_default_baseline_path_and_a_round_trip(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    result = {"loop": {"ticks": 120}, "cpu": "x"}
    path = save_baseline(result, "", "loop")
    assert path == Path(".whirl-bench/loop.json") and json.loads(path.read_text()) == result
    assert read_baseline("", "loop", ("loop",)) == result
    assert read_baseline(None, "loop", ("loop",)) is None  # no --compare
    with pytest.raises(WhirlError, match=r"\.whirl-bench/record\.json; run `whirl bench record --save` first"):
        read_baseline("", "record", ("kills",))


def test_learner_comparison_pairs_runs_by_threads_and_precision() -> None:
    def run(threads: int, precision: str, whirl: float, rrl: float | None) -> dict:
        r = {"threads": threads, "precision": precision, "bf16": precision == "bf16"}
        r["whirl"] = {"updates_per_s": whirl, "p50_ms": 1e3 / whirl, "p99_ms": 1.1e3 / whirl}
        if rrl is not None:
            r["residual_rl"] = {"updates_per_s": rrl, "p50_ms": 1e3 / rrl, "p99_ms": 1.2e3 / rrl}
        return r

    base = {"runs": [run(1, "fp32", 10.0, 40.0), run(2, "fp32", 16.0, None)]}
    cur = {"runs": [run(2, "fp32", 20.0, 50.0), run(1, "fp32", 12.5, 40.0), run(1, "bf16", 25.0, None)]}
    lines = compare_bench(cur, base).splitlines()
    assert lines[1] == "  threads 2 fp32 whirl: updates_per_s 20/16, p50_ms 50/62.5, p99_ms 55/68.8"
    assert lines[2] == "  threads 2 fp32 residual_rl: not in baseline"
    assert lines[3] == "  threads 1 fp32 whirl: updates_per_s 12.5/10, p50_ms 80/100, p99_ms 88/110"
    assert lines[4] == "  threads 1 fp32 residual_rl: updates_per_s 40/40, p50_ms 25/25, p99_ms 30/30"
    assert lines[5] == "  threads 1 bf16 whirl: not in baseline"
    # (a baseline from before `precision` was recorded: its bf16 flag says which)
    old = {"runs": [{k: v for k, v in run(1, "fp32", 10.0, 40.0).items() if k != "precision"}]}
    assert "threads 1 fp32 whirl: updates_per_s 12.5/10" in compare_bench(cur, old)


def test_a_baseline_from_another_cpu_is_flagged() -> None:
    assert machine_note({"cpu": "AMD EPYC"}, {"cpu": "AMD EPYC"}) == ""
    assert machine_note({"cpu": "AMD EPYC"}, {}) == ""
    note = machine_note({"cpu": "AMD EPYC"}, {"cpu": "Intel Xeon"})
    assert note == "note: the baseline ran on 'Intel Xeon', this run on 'AMD EPYC'; their timings do not compare\n"


@pytest.mark.parametrize(
    ("bench", "module", "fn", "keys", "held", "argv", "message"),
    [
        ("loop", "tools.teleop_run", "bench_loop", ("loop",), {"duration": 60.0}, ["--duration", "5"],
         "measured with --duration 60, this run with --duration 5"),
        ("loop", "tools.teleop_run", "bench_loop", ("loop",), {"cameras": []}, ["--cameras", "wrist,front"],
         "measured with no --cameras, this run with --cameras wrist,front"),
        ("learner", "tools.train", "bench_learner", ("runs",), {"steps": 100, "cameras": 0}, ["--steps", "20"],
         "measured with --steps 100, this run with --steps 20"),
        ("record", "tools.bench_record", "run", ("loop_without_recording", "loop_with_recording", "kills"),
         {"seconds": 30.0, "kills": 20}, ["--kills", "3"], "measured with --kills 20, this run with --kills 3"),
        ("record", "tools.bench_record", "run", ("loop_without_recording", "loop_with_recording", "kills"),
         {"seconds": 30.0, "kills": 20, "cameras": []}, ["--cameras", "wrist,front"],
         "measured with no --cameras, this run with --cameras wrist,front"),
        ("ui", "tools.bench_ui", "run", ("loop_with_tabs", "loop_ui_server_only"),
         {"seconds": 10.0, "tabs": 2, "no_pin": False}, ["--seconds", "2", "--tabs", "1"],
         "measured with --seconds 10 --tabs 2, this run with --seconds 2 --tabs 1"),
        ("retarget", "tools.bench_retarget", "run", ("methods",), {"input": None}, ["--input", "g.npz"],
         "measured with no --input, this run with --input /"),
    ],
)  # fmt: skip
def test_a_baseline_of_other_settings_is_refused_before_the_bench_runs(
    bench: str, module: str, fn: str, keys: tuple[str, ...], held: dict, argv: list[str], message: str,
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture,
) -> None:  # fmt: skip
    import importlib

    monkeypatch.setattr(importlib.import_module(module), fn, _never)
    path = tmp_path / "base.json"
    path.write_text(json.dumps({k: {} if k != "runs" else [] for k in keys} | {"settings": held}))
    assert main(["bench", bench, *argv, "--compare", str(path)]) == 2
    err = capsys.readouterr().err
    assert message in err and "do not compare" in err and str(path) in err, err


def _fake_loop(duration_s: float, *args: object) -> dict:
    keys = ("ticks", "rate_hz", "overruns", "skipped_control_deadlines", *T.COMPARE_KEYS)
    return {"loop": dict.fromkeys(keys, 1.0), "takeovers": 0, "scheduler": "off", "bare_pacing": None}


def test_a_legacy_baseline_s_settings_are_read_from_its_figures(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    path = tmp_path / "old.json"  # (a result from before `settings` was recorded)
    path.write_text(json.dumps(_fake_loop(60.0) | {"duration_s": 60.0}))
    monkeypatch.setattr(T, "bench_loop", _never)
    assert main(["bench", "loop", "--duration", "5", "--bare", "0", "--compare", str(path)]) == 2
    assert "measured with --duration 60, this run with --duration 5:" in capsys.readouterr().err
    monkeypatch.setattr(T, "bench_loop", _fake_loop)
    out = tmp_path / "new.json"
    assert main(["bench", "loop", "--duration", "60", "--bare", "0", "--compare", str(path), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "note: the baseline does not record --rt-priority\n" in printed
    assert "comparison with baseline (current / baseline): period_error_ms_p50 1/1" in printed
    settings = {"duration": 60.0, "bare": 0.0, "rt_priority": None, "cameras": [], "camera_device": "sim"}
    assert json.loads(out.read_text())["settings"] == settings
    # a result that records its settings compares with a run of the same, and notes nothing
    assert main(["bench", "loop", "--duration", "60", "--bare", "0", "--compare", str(out)]) == 0
    assert "does not record" not in capsys.readouterr().out
    # with no camera the camera device is no setting of the run (it was, and a like run was refused)
    args = ["bench", "loop", "--duration", "60", "--bare", "0", "--camera-device", "emulated"]
    assert main([*args, "--compare", str(out), "--json", str(tmp_path / "emu.json")]) == 0
    assert json.loads((tmp_path / "emu.json").read_text())["settings"]["camera_device"] == "sim"


def test_record_comparison_gives_current_over_baseline() -> None:
    from tools.bench_record import compare

    def result(scale: float) -> dict:
        loop = {"tick_work_ms_p50": 1.0 * scale, "tick_work_ms_p99": 2.0 * scale, "period_error_ms_p50": 0.01,
                "period_error_ms_p99": 0.5 * scale, "overruns": 2}  # fmt: skip
        return {
            "loop_without_recording": loop, "loop_with_recording": loop | {"tick_work_ms_p50": 1.5 * scale},
            "recording_cost_fraction_of_budget": {"tick_work_ms_p50": 0.06 * scale, "tick_work_ms_p99": 0.0},
            "kills": {"n": 3, "lost_s_p50": 0.1 * scale, "lost_s_max": 0.2 * scale, "within_0_5_s": 3},
            "file": {"bytes": 10, "bytes_per_s": 1e5, "messages": 4000}, "read_messages_per_s": 2e5 / scale,
            "writer_memory": {"bytes_per_chunk": 0.5 * scale, "chunks": 2000},
        }  # fmt: skip

    lines = compare(result(2.0), result(1.0)).splitlines()
    assert lines[0] == "comparison with baseline (current / baseline):"
    assert lines[2] == (
        "  loop_with_recording: tick_work_ms_p50 3/1.5, tick_work_ms_p99 4/2, period_error_ms_p50 0.01/0.01, "
        "period_error_ms_p99 1/0.5, overruns 2/2"
    )
    assert lines[4] == "  kills: lost_s_p50 0.2/0.1, lost_s_max 0.4/0.2, within_0_5_s 3/3"
    assert lines[6] == "  read_messages_per_s 1e+05/2e+05"
    assert lines[7] == "  writer_memory: bytes_per_chunk 1/0.5"
    old = result(1.0)
    del old["writer_memory"]  # (a baseline from before it was measured: no line for it)
    assert len(compare(result(2.0), old).splitlines()) == 7


@pytest.mark.parametrize(
    ("bench", "module", "fn", "text", "message"),
    [
        ("loop", "tools.teleop_run", "bench_loop", '{"loop": 5}', "'loop' is int, not dict"),
        ("learner", "tools.train", "bench_learner", '{"runs": {"threads": 1}}', "'runs' is dict, not list"),
        ("retarget", "tools.bench_retarget", "run", '{"methods": []}', "'methods' is list, not dict"),
        ("ui", "tools.bench_ui", "run", '{"loop_with_tabs": null, "loop_ui_server_only": {}}',
         "'loop_with_tabs' is NoneType, not dict"),
        ("record", "tools.bench_record", "run",
         '{"loop_without_recording": {}, "loop_with_recording": "x", "kills": {}}', "'loop_with_recording' is str"),
        ("loop", "tools.teleop_run", "bench_loop", '{"loop": {}, "settings": "x"}', "'settings' is str, not dict"),
    ],
)  # fmt: skip
def test_a_damaged_baseline_is_refused_before_the_bench_runs(
    bench: str, module: str, fn: str, text: str, message: str,
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture,
) -> None:  # fmt: skip
    import importlib

    monkeypatch.setattr(importlib.import_module(module), fn, _never)
    path = tmp_path / "damaged.json"
    path.write_text(text)
    assert main(["bench", bench, "--compare", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"is a damaged `whirl bench {bench}` result ({message}" in err and str(path) in err, err


def test_damaged_figures_in_a_baseline_are_left_out_of_the_comparison() -> None:
    from tools.bench_retarget import compare as compare_retarget
    from tools.bench_ui import compare as compare_ui

    m = {"p50_us": 10.0, "p99_us": 20.0}
    got = compare_retarget(
        {"methods": {"hybrid": m, "direct": m}}, {"methods": {"hybrid": {"p50_us": "x", "p99_us": 10.0}, "direct": 3}}
    )
    assert got.splitlines()[1:] == ["  hybrid: p99_us 20/10", "  direct: not in baseline"]
    loop = dict.fromkeys(T.COMPARE_KEYS, 2.0)
    got = T.compare_loop(
        {"loop": loop, "cameras": {"device": "sim", "streams": []}},
        {"loop": {"period_error_ms_p50": "x", "overruns": 1}, "cameras": 7},
    )
    assert (
        got == "comparison with baseline (current / baseline): overruns 2/1"
    )  # (a damaged cameras entry tells nothing)
    no_streams = {"loop": loop, "cameras": {"device": "emulated", "streams": []}}  # (no stream: the device is no part)
    assert "not like for like" not in T.compare_loop(
        no_streams, {"loop": loop, "cameras": {"device": "sim", "streams": []}}
    )
    runs = [{"threads": 1, "precision": "fp32", "whirl": {"updates_per_s": 10.0}}]
    assert compare_bench({"runs": runs}, {"runs": [{"threads": "1"}, 5, {"threads": 1, "whirl": None}]}).endswith(
        "threads 1 fp32 whirl: not in baseline"
    )
    tables = {"loop_ui_server_only": {"overruns": 1}, "loop_with_tabs": {"overruns": 2}}
    assert "loop_with_tabs: overruns 2/2" in compare_ui(tables, tables | {"loop_ui_server_only": {"overruns": []}})


def test_a_run_is_saved_before_its_comparison_is_printed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    base, saved = tmp_path / "base.json", tmp_path / "new.json"
    base.write_text(json.dumps(_fake_loop(60.0)))
    monkeypatch.setattr(T, "bench_loop", _fake_loop)

    def broken(current: dict, baseline: dict) -> str:
        raise RuntimeError("the comparison failed")

    monkeypatch.setattr(T, "compare_loop", broken)
    with pytest.raises(RuntimeError, match="the comparison failed"):
        main(["bench", "loop", "--duration", "1", "--compare", str(base), "--save", str(saved)])
    assert json.loads(saved.read_text())["loop"]["ticks"] == 1.0


def test_a_result_names_its_commit_host_and_time_and_a_baseline_of_others_is_labelled(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    import subprocess

    from tools import baseline as B

    result = B.stamp({"cpu": "x"})
    head = subprocess.run(["git", "-C", str(B.REPO), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True)
    assert result["commit"] is not None and result["commit"].removesuffix("-dirty") == head.stdout.strip()
    assert result["host"] and result["created"].endswith("Z")
    assert B.provenance_note(result, dict(result)) == ""
    old = {"host": "rig-2", "commit": "0123456789ab", "created": "2026-12-01T10:00:00Z"}
    assert B.provenance_note({"host": "rig-1", "commit": "0123456789ab"}, old) == (
        "note: the baseline is of host rig-2, commit 0123456789ab (saved 2026-12-01T10:00:00Z); this run: host rig-1, "
        "commit 0123456789ab\n"
    )
    assert "baseline is of host unknown, commit unknown (saved at an unknown time)" in B.provenance_note(result, {})
    monkeypatch.setattr(B, "REPO", tmp_path)  # (an installed copy, outside a checkout)
    assert B.commit() is None
    base = tmp_path / "base.json"
    base.write_text(json.dumps(_fake_loop(60.0) | {"host": "rig-2", "commit": "abc", "created": "then"}))
    monkeypatch.setattr(T, "bench_loop", _fake_loop)
    assert main(["bench", "loop", "--duration", "1", "--compare", str(base), "--json", str(tmp_path / "r.json")]) == 0
    assert "note: the baseline is of host rig-2, commit abc (saved then); this run: host " in capsys.readouterr().out
    assert {"commit", "host", "created", "cpu", "settings"} <= set(json.loads((tmp_path / "r.json").read_text()))


def test_the_default_save_path_is_checked_before_the_bench_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / ".whirl-bench").write_text("")  # (a file where the baselines' folder goes)
    monkeypatch.setattr(T, "bench_loop", _never)
    assert main(["bench", "loop", "--save"]) == 2
    assert "cannot write .whirl-bench/loop.json: a part of .whirl-bench is a file" in capsys.readouterr().err
