"""`whirl calibrate` (no subcommand): serve the calibration wizard and print its URL.

Wiring into an existing argparse tree (the `calibrate` parser that holds the `fit` subcommand):

    c = sub.add_parser("calibrate", help="glove-to-LEAP calibration")
    from calibration.ui.cli import add_arguments, run
    add_arguments(c)
    c.set_defaults(func=run)
    csub = c.add_subparsers(dest="calibrate_command", required=False)

or stand-alone: `python -m calibration.ui.cli [flags]` / `main(argv)`.
"""

from __future__ import annotations

import argparse
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from calibration.ui.capture import CaptureConfig
from retarget import METHODS
from retarget.errors import ConfigError, WhirlError


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the wizard's flags to `parser` (e.g. the `whirl calibrate` parser)."""
    parser.add_argument("--glove", choices=["standin", "real"], default="standin",
                        help="standin: a UI-driven stand-in hand (no hardware); real: the Manus bridge")  # fmt: skip
    parser.add_argument("--glove-address", default="tcp://127.0.0.1:8000", help="the Manus bridge's PUSH endpoint")
    parser.add_argument("--glove-bind", action="store_true", help="bind instead of connect (when the bridge connects)")
    parser.add_argument("--glove-format", default="auto", choices=["auto", "ergonomics_csv", "skeleton_csv", "msgpack"])
    parser.add_argument("--host", default="127.0.0.1", help="address to serve the page on (default 127.0.0.1)")
    parser.add_argument(
        "--port",
        type=int,
        default=8080,
        help="port of the page (0: any free port; a busy one: the next free one, as printed; default 8080)",
    )
    parser.add_argument("--output-dir", type=Path, default=Path("~/.whirl/calibrations"),
                        help="folder of named operator calibrations (default ~/.whirl/calibrations)")  # fmt: skip
    parser.add_argument("--load", type=Path, metavar="CAL.json", help="a calibration to load and test at start")
    parser.add_argument("--operator", default="operator", help="initial calibration name")
    parser.add_argument("--method", choices=METHODS, default="hybrid", help="retargeting method of the live mirror")
    parser.add_argument("--settle", type=float, default=CaptureConfig.settle_s, metavar="S",
                        help=f"seconds to get into a posture before recording ({CaptureConfig.settle_s})")  # fmt: skip
    parser.add_argument("--window", type=float, default=CaptureConfig.window_s, metavar="S",
                        help=f"seconds recorded per posture (default {CaptureConfig.window_s})")  # fmt: skip
    parser.add_argument("--duration", type=float, metavar="S", help="exit after S seconds (headless runs, tests)")
    return parser


def build_parser() -> argparse.ArgumentParser:
    return add_arguments(
        argparse.ArgumentParser(prog="whirl calibrate", description="Glove-to-LEAP calibration wizard in the browser.")
    )


def add_parser(
    subparsers: argparse._SubParsersAction[argparse.ArgumentParser], name: str = "ui"
) -> argparse.ArgumentParser:
    """Add the wizard as a subcommand `name` of `subparsers` (alternative wiring)."""
    p = subparsers.add_parser(name, help="calibration wizard in the browser (viser)")
    add_arguments(p)
    p.set_defaults(func=run)
    return p


def config_from_args(a: argparse.Namespace):  # -> CalibrationAppConfig (viser imported lazily)
    from calibration.ui.app import CalibrationAppConfig
    from teleop.glove.manus_zmq import ManusZmqConfig

    if a.duration is not None and not 0 < a.duration < 1e7:
        raise ConfigError(f"--duration must be > 0 seconds (and finite), got {a.duration}")
    glove_config = None
    if a.glove == "real":
        glove_config = ManusZmqConfig(address=a.glove_address, bind=a.glove_bind, format=a.glove_format)
    return CalibrationAppConfig(
        glove=a.glove,
        glove_address=a.glove_address,
        glove_config=glove_config,
        host=a.host,
        port=a.port,
        output_dir=a.output_dir,
        load=a.load,
        method=a.method,
        operator=a.operator,
        capture=CaptureConfig(settle_s=a.settle, window_s=a.window),
    )


def run(a: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """Serve the wizard until Ctrl-C, `--duration` seconds, or `stop` is set. Prints the URL line."""
    from calibration.ui.app import CalibrationApp

    app = CalibrationApp(config_from_args(a)).start()
    try:
        print(f"whirl calibrate: open {app.url} in a browser (Ctrl-C to quit)", flush=True)
        event = stop or threading.Event()
        try:
            event.wait(a.duration)
        except KeyboardInterrupt:
            pass
    finally:
        app.stop()
        snap = app.state.snapshot()
        if snap.fitted is not None and snap.saved_path is None:  # (quitting is no reason to lose it unnoticed)
            print(
                "whirl calibrate: warning: the last fitted calibration was not saved (Save in the wizard writes it)",
                file=sys.stderr,
            )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        return run(a)
    except WhirlError as exc:
        print(f"whirl calibrate: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
