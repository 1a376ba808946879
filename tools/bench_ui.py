"""`whirl bench ui`: the loop's timing while the live mirror is open in browser tabs (headless Chromium).

On a machine without a GPU the browser draws the 3D view in software on the same cores as the loop.
`pinned` runs the documented set-up: the loop thread on CPU 0 at SCHED_FIFO 50 (when allowed), the
browser under `taskset` on the other CPUs.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from retarget.errors import ConfigError, WhirlError
from teleop.timing import TimingStats

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
]  # fmt: skip


def timing_window(stats: TimingStats, start: int, overruns0: int) -> dict[str, Any]:
    """Period error p50/p99/max [ms] and overruns of the loop ticks since tick `start`."""
    e = stats.period_err.since(start) * 1e3
    return {
        "ticks": len(e),
        "period_error_ms_p50": float(np.percentile(e, 50)),
        "period_error_ms_p99": float(np.percentile(e, 99)),
        "period_error_ms_max": float(e.max()),
        "overruns": stats.overruns - overruns0,
    }


def _fifo_allowed() -> bool:
    try:
        old = (os.sched_getscheduler(0), os.sched_getparam(0))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, old[0], old[1])
        return True
    except (OSError, AttributeError):
        return False


def run(seconds: float = 10.0, tabs: int = 2, pinned: bool = True) -> dict[str, Any]:
    if not 1.0 <= seconds <= 3600 or tabs < 0:  # (a window of 120 ticks at least, for its p99)
        raise ConfigError(
            f"seconds must be >= 1 (at most 3600) and tabs >= 0 (0: the server without a page), got {seconds}, {tabs}"
        )
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as exc:
        raise WhirlError("bench ui needs playwright (pip install -e '.[dev]') and Chromium") from exc
    if not Path(CHROMIUM).exists():
        raise WhirlError(f"bench ui needs Chromium at {CHROMIUM} (apt-get install chromium)")
    from teleop.ui.mirror import MirrorConfig
    from teleop.ui.run import BackgroundUI, UIRunConfig
    from tools.teleop_run import TeleopRunConfig

    cpus = sorted(os.sched_getaffinity(0))
    pin = pinned and len(cpus) >= 2 and shutil.which("taskset") is not None
    fifo = pin and _fifo_allowed()
    cfg = TeleopRunConfig(
        duration_s=None, cpu_affinity=(cpus[0],) if pin else None, realtime_priority=50 if fifo else None
    )
    with tempfile.TemporaryDirectory() as tmp:
        exe = CHROMIUM
        if pin:
            wrapper = Path(tmp) / "chromium"
            others = ",".join(str(c) for c in cpus[1:])
            wrapper.write_text(f'#!/bin/sh\nexec taskset -c {others} {CHROMIUM} "$@"\n')
            wrapper.chmod(0o755)
            exe = str(wrapper)
        with BackgroundUI(cfg, UIRunConfig(mirror=MirrorConfig(port=0))) as s:
            loop, app = s.loop, s.app
            time.sleep(1.0)
            n0, o0 = loop.stats.period_err.n, loop.stats.overruns
            time.sleep(min(seconds, 5.0))
            without = timing_window(loop.stats, n0, o0)
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
                t0 = time.monotonic()
                pages = [browser.new_page(viewport={"width": 640, "height": 480}) for _ in range(tabs)]
                for page in pages:
                    page.goto(app.url)
                    page.wait_for_selector("canvas", timeout=60_000)
                load_s = time.monotonic() - t0
                deadline = time.monotonic() + 20
                while app.clients < tabs and time.monotonic() < deadline:
                    time.sleep(0.05)
                time.sleep(1.0)
                n1, o1 = loop.stats.period_err.n, loop.stats.overruns
                time.sleep(seconds)
                with_tabs = timing_window(loop.stats, n1, o1)
                browser.close()
    return {
        "seconds": seconds,
        "tabs": tabs,
        "pinned": pin,
        "scheduler": "SCHED_FIFO 50" if fifo else "default",
        "page_load_s": load_s,
        "loop_ui_server_only": without,
        "loop_with_tabs": with_tabs,
        "mirror_frames": app.frames,
    }


def legacy_settings(result: dict[str, Any]) -> dict[str, Any]:
    """The settings a `run` result from before they were recorded tells of (--no-pin: not its `pinned`, which
    also says whether the machine allowed pinning)."""
    return {"seconds": float(result["seconds"]), "tabs": int(result["tabs"])}


def format_result(r: dict[str, Any]) -> str:
    a, b = r["loop_ui_server_only"], r["loop_with_tabs"]
    return (
        f"UI server only: period error p99 {a['period_error_ms_p99']:.3f} ms, max {a['period_error_ms_max']:.3f} ms, "
        f"overruns {a['overruns']} ({a['ticks']} ticks)\n"
        f"{r['tabs']} tab(s) open ({'loop pinned, ' + r['scheduler'] if r['pinned'] else 'not pinned'}): "
        f"period error p99 {b['period_error_ms_p99']:.3f} ms, max {b['period_error_ms_max']:.3f} ms, "
        f"overruns {b['overruns']} ({b['ticks']} ticks); page load {r['page_load_s']:.1f} s"
    )


def compare(current: dict[str, Any], baseline: dict[str, Any]) -> str:
    """Current / baseline: the loop's period error and overruns, server only and with the tabs, and the page load."""
    from tools.baseline import ratios

    keys = ("period_error_ms_p50", "period_error_ms_p99", "period_error_ms_max", "overruns")
    lines = ["comparison with baseline (current / baseline):"]
    for part in ("loop_ui_server_only", "loop_with_tabs"):
        lines.append(f"  {part}: " + ratios(current[part], baseline[part], keys))
    lines.append("  " + ratios(current, baseline, ("page_load_s", "tabs")))
    return "\n".join(lines)
