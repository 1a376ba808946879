"""`whirl bench record`: what recording costs the loop, what a SIGKILL loses, how fast sessions read.

1. The same scripted session twice, without and with `--record`, side by side: tick work and period
   error p50/p99, as a fraction of the 8.33 ms budget.
2. `kills` times: a `whirl teleop --scripted --record` subprocess is killed with SIGKILL at a random
   moment; the file is recovered and the data lost is the kill's wall time minus the last message's.
3. Reading: messages per second through the tolerant reader (decode included) on the recorded file.
4. The writer's memory per chunk (`writer_memory`): what a long session's recorder keeps growing, traced.
"""

from __future__ import annotations

import os
import platform
import random
import signal
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

from retarget.errors import ConfigError
from teleop.devices import DevicesConfig
from teleop.interfaces import HandState
from teleop.record.reader import load_transitions, read_session
from teleop.record.recorder import RecorderConfig, SessionMetadata, SessionRecorder
from teleop.record.repair import recover
from tools.teleop_run import TeleopRunConfig, measured_run

REPO = Path(__file__).resolve().parents[1]
BUDGET_MS = 1000.0 / 120.0


def _loop_figures(seconds: float, record: str | None, cameras: tuple[str, ...] = ()) -> dict[str, Any]:
    devices = DevicesConfig(cameras=cameras)  # (rendering both times: the difference is their recording's)
    report = measured_run(TeleopRunConfig(scripted=True, duration_s=seconds, record=record, devices=devices))
    t = report.timing
    keys = ("tick_work_ms_p50", "tick_work_ms_p99", "period_error_ms_p50", "period_error_ms_p99", "overruns")
    out: dict[str, Any] = {k: t[k] for k in keys}
    out["recording"] = report.recording
    return out


def record_and_kill(directory: Path, after_s: float, min_bytes: int = 50_000, duration_s: float = 120.0) -> float:
    """Start `whirl teleop --scripted --record directory` in a subprocess, wait until its file has `min_bytes`,
    let it record `after_s` more seconds, SIGKILL it; -> the kill's wall time [s since the epoch]."""
    return record_and_signal(directory, after_s, signal.SIGKILL, min_bytes, duration_s)[0]


def record_and_signal(
    directory: Path, after_s: float, sig: int, min_bytes: int = 50_000, duration_s: float = 120.0,
    extra: tuple[str, ...] = (),
) -> tuple[float, int]:  # fmt: skip
    """`record_and_kill` with another signal `sig` (and `extra` teleop arguments); -> (the signal's wall time [s
    since the epoch], the process's exit status)."""
    cmd = [sys.executable, "-m", "tools.cli", "teleop", "--scripted", "--duration", str(duration_s),
           "--record", str(directory), *extra]  # fmt: skip
    env = os.environ | {"PYTHONUNBUFFERED": "1"}
    directory.mkdir(parents=True, exist_ok=True)
    log = directory / "teleop.stderr"  # (a file, not a pipe: an unread pipe that fills would stall the recorder)
    with open(log, "wb") as err:
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=err)
        try:
            deadline = time.monotonic() + 120.0
            while time.monotonic() < deadline:
                files = list(directory.glob("*.mcap"))
                if files and files[0].stat().st_size > min_bytes:
                    break
                if proc.poll() is not None:
                    tail = log.read_bytes()[-2000:].decode(errors="replace")
                    raise RuntimeError(f"teleop exited early with {proc.returncode}: {tail}")
                time.sleep(0.05)
            else:
                raise RuntimeError("the recording did not start within 120 s")
            time.sleep(after_s)
            t_kill = time.time()
            proc.send_signal(sig)
            proc.wait(30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
    return t_kill, int(proc.returncode)


def _one_kill(directory: Path, rng: random.Random, cameras: tuple[str, ...] = ()) -> dict[str, float]:
    extra = ("--cameras", ",".join(cameras)) if cameras else ()
    t_kill = record_and_signal(directory, rng.uniform(0.5, 4.0), signal.SIGKILL, extra=extra)[0]
    path = next(directory.glob("*.mcap"))
    fixed = directory / "recovered.mcap"
    rep = recover(path, fixed)
    s = read_session(fixed)
    last = max(ts[-1] for ts in s.log_times.values()) / 1e9
    n_transitions = len(load_transitions(fixed))
    return {"lost_s": t_kill - last, "messages": float(rep.messages), "transitions": float(n_transitions)}


def writer_memory(directory: Path, chunks: int = 2000) -> dict[str, Any]:
    """The recorder's Python memory growth per chunk (tracemalloc): a recorder fed a hand's command and state per
    tick, closing a chunk after each (`flush_interval_s` 0.1 ms), traced over `chunks` ticks after 100 untraced.
    A session closes a chunk every 0.2 s (`RecorderConfig.flush_interval_s`): 5 a second, 144 000 in 8 h.
    The chunks are counted by the on-disk index (`teleop/record/chunk_index_spill.py`); where this mcap gives it
    no place (`index_on_disk` false), from the file's summary, shared out over the ticks."""
    if chunks < 100:
        raise ConfigError(f"chunks must be >= 100 (the ticks to trace), got {chunks}")
    config = RecorderConfig(flush_interval_s=1e-4, fsync_interval_s=10.0)
    path = directory / "memory.mcap"
    rec = SessionRecorder(path, SessionMetadata(task="pick_cube", robot="sim"), config)
    q = np.zeros(16)
    k = 0

    def ticks(n: int) -> None:
        nonlocal k
        for _ in range(n):
            t = k / 120
            rec.hand_command(t, q)
            rec.hand_state(HandState(t=t, q=q, dq=q, current_ma=q))
            rec.end_tick()
            k += 1
            time.sleep(0.0005)  # (the writer closes the tick's chunk meanwhile)
        time.sleep(0.05)

    with rec:
        spill = rec.chunk_indexes
        ticks(100)
        n0 = len(spill) if spill is not None else 0
        tracemalloc.start()
        try:
            before = tracemalloc.get_traced_memory()[0]
            ticks(chunks)
            grown = tracemalloc.get_traced_memory()[0] - before
        finally:
            tracemalloc.stop()
        n = len(spill) - n0 if spill is not None else 0
        on_disk = spill.bytes if spill is not None else 0
    if spill is None:
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        total = summary.statistics.chunk_count if summary is not None and summary.statistics is not None else 0
        n = round(total * chunks / k)
    return {
        "ticks": chunks, "chunks": n, "bytes_per_chunk": grown / max(n, 1), "index_on_disk": spill is not None,
        "index_bytes_on_disk": on_disk,
    }  # fmt: skip


def run(seconds: float = 30.0, kills: int = 20, seed: int = 0, cameras: tuple[str, ...] = ()) -> dict[str, Any]:
    """`cameras`: the simulator's camera streams rendered in both loops and recorded in the second (and the killed
    runs'): the cost of recording images, the heaviest stream (each loop renders them either way)."""
    if kills < 1:
        raise ConfigError(f"kills must be >= 1 (the SIGKILL recoveries to measure), got {kills}")
    if not 1 <= seconds <= 3600:
        raise ConfigError(f"seconds must be 1 to 3600 per loop, got {seconds}")
    with tempfile.TemporaryDirectory(prefix="whirl-bench-record-") as tmp:
        without = _loop_figures(seconds, None, cameras)
        with_rec = _loop_figures(seconds, tmp, cameras)
        path = Path(with_rec.pop("recording"))
        without.pop("recording")
        size = path.stat().st_size
        t0 = time.perf_counter()
        s = read_session(path)
        dt = time.perf_counter() - t0
        n = sum(len(v) for v in s.messages.values())
        memory = writer_memory(Path(tmp))
        rng = random.Random(seed)
        kill_results = []
        for k in range(kills):
            d = Path(tmp) / f"kill{k}"
            d.mkdir()
            kill_results.append(_one_kill(d, rng, cameras))
    lost = np.array([r["lost_s"] for r in kill_results]) if kill_results else np.zeros(0)
    cost = {k: (with_rec[k] - without[k]) / BUDGET_MS for k in ("tick_work_ms_p50", "tick_work_ms_p99")}
    return {
        "seconds": seconds,
        "cameras": list(cameras),
        "loop_without_recording": without,
        "loop_with_recording": with_rec,
        "recording_cost_fraction_of_budget": cost,
        "file": {"bytes": size, "bytes_per_s": size / seconds, "messages": n},
        "read_messages_per_s": n / dt,
        "writer_memory": memory,
        "kills": {
            "n": kills,
            "lost_s_max": float(lost.max()) if len(lost) else None,
            "lost_s_p50": float(np.median(lost)) if len(lost) else None,
            "lost_s_all": [round(float(x), 4) for x in lost],
            "within_0_5_s": int((lost <= 0.5).sum()),
        },
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
    }


def legacy_settings(result: dict[str, Any]) -> dict[str, Any]:
    """The settings a `run` result from before they were recorded tells of."""
    return {
        "seconds": float(result["seconds"]), "kills": int(result["kills"]["n"]), "cameras": result.get("cameras", []),
    }  # fmt: skip


def compare(current: dict[str, Any], baseline: dict[str, Any]) -> str:
    """Current / baseline: the loop without and with recording, the recording's cost, what a SIGKILL lost, the
    file's rate and the read rate."""
    from tools.baseline import ratios, table

    loop = ("tick_work_ms_p50", "tick_work_ms_p99", "period_error_ms_p50", "period_error_ms_p99", "overruns")
    parts = {
        "loop_without_recording": loop,
        "loop_with_recording": loop,
        "recording_cost_fraction_of_budget": ("tick_work_ms_p50", "tick_work_ms_p99"),
        "kills": ("lost_s_p50", "lost_s_max", "within_0_5_s"),
        "file": ("bytes_per_s", "messages"),
    }
    lines = ["comparison with baseline (current / baseline):"]
    for part, keys in parts.items():
        lines.append(f"  {part}: " + ratios(table(current, part), table(baseline, part), keys))
    lines.append("  " + ratios(current, baseline, ("read_messages_per_s",)))
    if "writer_memory" in current and "writer_memory" in baseline:  # (not measured before session 38)
        keys = ("bytes_per_chunk",)
        lines.append(
            "  writer_memory: " + ratios(table(current, "writer_memory"), table(baseline, "writer_memory"), keys)
        )
    return "\n".join(lines)


def format_result(r: dict[str, Any]) -> str:
    a, b = r["loop_without_recording"], r["loop_with_recording"]
    c = r["recording_cost_fraction_of_budget"]
    k = r["kills"]
    lines = [
        f"loop without / with recording ({r['seconds']:.0f} s each"
        + (f"; cameras {', '.join(r['cameras'])} rendered in both):" if r.get("cameras") else "):"),
        f"  tick work p50 {a['tick_work_ms_p50']:.3f} / {b['tick_work_ms_p50']:.3f} ms, "
        f"p99 {a['tick_work_ms_p99']:.3f} / {b['tick_work_ms_p99']:.3f} ms",
        f"  period error p99 {a['period_error_ms_p99']:.3f} / {b['period_error_ms_p99']:.3f} ms, "
        f"overruns {a['overruns']} / {b['overruns']}",
        f"  recording cost: p50 {100 * c['tick_work_ms_p50']:.2f} %, p99 {100 * c['tick_work_ms_p99']:.2f} % "
        f"of the 8.33 ms budget",
        f"file: {r['file']['bytes'] / 1e6:.2f} MB ({r['file']['bytes_per_s'] / 1e3:.0f} kB/s), "
        f"{r['file']['messages']} messages; read {r['read_messages_per_s']:,.0f} messages/s",
    ]
    if "writer_memory" in r:
        m = r["writer_memory"]
        where = "on disk" if m["index_on_disk"] else "in memory"
        lines.append(
            f"writer memory: {m['bytes_per_chunk']:.1f} B per chunk over {m['chunks']} chunks (chunk index {where})"
        )
    if k["n"]:
        lines.append(
            f"SIGKILL x{k['n']}: lost p50 {k['lost_s_p50']:.3f} s, max {k['lost_s_max']:.3f} s; "
            f"{k['within_0_5_s']}/{k['n']} within 0.5 s"
        )
    return "\n".join(lines)
