"""The `whirl` command line."""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from retarget import METHODS
from retarget.atomic import atomic_write, check_output_file
from retarget.errors import WhirlError
from tools.baseline import baseline_path, read_baseline
from tools.worker_pool import Terminated, sigterm_raises

CAMERA_CHOICES = ("auto", "sim", "realsense", "emulated")  # = teleop.devices.CAMERA_CHOICES (kept light to import)


def _cmd_retarget(a: argparse.Namespace) -> int:
    from calibration.calibration import Calibration
    from retarget import make_retargeter
    from retarget.glove import GloveTrajectory

    out = Path(a.output)
    if out.suffix != ".npz":
        raise WhirlError(f"--output {out}: a retargeted trajectory is an .npz file (e.g. {out.with_suffix('.npz')})")
    if out.resolve() == Path(a.input).resolve():
        raise WhirlError(f"--output {out} is the input: give another file (the glove recording would be replaced)")
    check_output_file(out)
    traj = GloveTrajectory.load(a.input)
    cal = Calibration.load(a.calibration) if a.calibration else Calibration.nominal()
    r = make_retargeter(a.method, cal)
    r.warm_up()  # (the kernels' first-call compile is not the retargeter's rate)
    n = len(traj)
    q = np.zeros((n, 16))
    ok = np.zeros(n, dtype=bool)
    t0 = time.perf_counter()
    for i, s in enumerate(traj.samples()):
        res = r.retarget(s)
        q[i], ok[i] = res.q, res.ok
    dt = time.perf_counter() - t0
    atomic_write(out, lambda f: np.savez(f, q=q, ok=ok, t=traj.t))
    print(f"{a.method}: {n} frames in {dt:.2f} s ({n / dt:,.0f} frames/s), {int((~ok).sum())} refused -> {out}")
    return 0


def _cmd_calibrate_fit(a: argparse.Namespace) -> int:
    from calibration.fit import fit_calibration
    from retarget.glove import GloveTrajectory

    out = Path(a.output)
    if any(out.resolve() == Path(getattr(a, p)).resolve() for p in ("open", "half", "closed")):
        raise WhirlError(f"--output {out} is one of the captures: give another file (the capture would be replaced)")
    check_output_file(out)
    captures = {p: GloveTrajectory.load(getattr(a, p)) for p in ("open", "half", "closed")}
    cal, report = fit_calibration(captures, operator=a.operator)
    print(report.format())
    print(f"wrote {cal.save(a.output)}")
    return 0


def _cmd_bench_retarget(a: argparse.Namespace) -> int:
    from tools import bench_retarget as B

    settings = {"input": None if a.input is None else str(Path(a.input).resolve())}
    base = read_baseline(a.compare, "retarget", {"methods": dict}, settings, B.legacy_settings)
    result = B.run(a.input, tuple(a.methods), peer=not a.no_peer, dex_urdf=a.dex_urdf, unit_ablation=a.unit_ablation)
    print(B.format_table(result))
    return _bench_outputs(a, "retarget", result, base, B.compare, settings, B.legacy_settings)


def _bench_outputs(
    a: argparse.Namespace,
    bench: str,
    result: dict[str, Any],
    base: dict[str, Any] | None,
    compare: Callable[[dict[str, Any], dict[str, Any]], str],
    settings: dict[str, Any],
    legacy: Callable[[dict[str, Any]], dict[str, Any]],
) -> int:
    """--json, --compare (with `base`, read before the bench ran and checked to hold the same `settings`; `legacy`
    reads them from a result that does not record them) and --save of a bench's result."""
    from tools.baseline import machine_note, provenance_note, save_baseline, stamp, unrecorded_note, write_json

    stamp(result)
    result["settings"] = settings
    if a.json:
        print(f"wrote {write_json(result, a.json)}")
    if a.save is not None:  # (before the comparison: what it prints is no reason to lose the run)
        print(f"saved baseline {save_baseline(result, a.save, bench)}")
    if base is not None:
        notes = provenance_note(result, base) + machine_note(result, base) + unrecorded_note(result, base, legacy)
        print(notes + compare(result, base))
    return 0


def _devices_config(a: argparse.Namespace):  # -> DevicesConfig
    from teleop.devices import DevicesConfig
    from teleop.glove.manus_zmq import ManusZmqConfig
    from teleop.pedal import PedalConfig
    from teleop.spacemouse import SpaceMouseConfig

    return DevicesConfig(
        robot=a.robot,
        glove=a.glove,
        spacemouse=a.spacemouse,
        pedal=a.pedal,
        glove_config=ManusZmqConfig(address=a.glove_address, bind=a.glove_bind, format=a.glove_format),
        spacemouse_config=SpaceMouseConfig(device_path=a.spacemouse_path),
        pedal_config=PedalConfig(device_path=a.pedal_device, key=a.pedal_key, mode=a.pedal_mode),
        hand_port=a.hand_port,
        franka_host=a.franka_host,
        sim_meshes=a.meshes,
        replay=a.replay,
        cameras=_camera_names(a),
        camera_fps=a.camera_fps,
        cameras_optional=a.cameras is None and not a.camera_serial,
        camera_device=a.camera_device,
        camera_serials=_camera_serials(a.camera_serial),
        camera_size=_camera_size(a.camera_size),
    )


def _camera_names(a: argparse.Namespace) -> tuple[str, ...]:
    if a.cameras is None:  # default: the cameras named by serial, or with --record the simulator's wrist and front
        if a.camera_serial:
            return tuple(n for n, _ in _camera_serials(a.camera_serial))
        return ("wrist", "front") if a.record and a.robot == "sim" and a.camera_device in ("auto", "sim") else ()
    return () if a.cameras == "none" else tuple(c for c in a.cameras.split(",") if c)


def _camera_serials(items: list[str] | None) -> tuple[tuple[str, str], ...]:
    """`--camera-serial wrist=230322270000` (repeated) -> (("wrist", "230322270000"), ...)."""
    out = []
    for item in items or ():
        name, sep, serial = item.partition("=")
        if not sep or not name or not serial:
            raise WhirlError(f"--camera-serial wants NAME=SERIAL (e.g. wrist=230322270000), got {item!r}")
        out.append((name, serial))
    return tuple(out)


def _camera_size(text: str) -> tuple[int, int]:
    """`--camera-size 640x480` -> (640, 480)."""
    w, sep, h = text.lower().partition("x")
    if not sep or not w.isdigit() or not h.isdigit():
        raise WhirlError(f"--camera-size wants WIDTHxHEIGHT in pixels (e.g. 640x480), got {text!r}")
    return int(w), int(h)


def _cmd_cameras_list(a: argparse.Namespace) -> int:
    from teleop.realsense import list_realsense
    from teleop.realsense_emulator import EmulatedDevice, EmulatedRealSense

    sdk = (
        EmulatedRealSense((EmulatedDevice("900000000000", "Intel RealSense D405"), EmulatedDevice("900000000001")))
        if a.emulated
        else "pyrealsense2"
    )
    devices = list_realsense(sdk)
    if a.json:
        print(json.dumps(devices, indent=2))
    elif not devices:
        print("no RealSense connected")
    for d in devices if not a.json else ():
        print(f"{d['serial']}  {d['name']}  firmware {d['firmware']}  color: {' '.join(d['color_profiles'])}")
    return 0


def _cmd_teleop(a: argparse.Namespace) -> int:
    from tools.teleop_run import TeleopRunConfig, run_teleop

    if a.record_on_start and not (a.ui and a.record):  # (it was ignored: a run recorded from its start, or nothing)
        raise WhirlError(
            "--record-on-start is for --ui --record DIR: it records from the first episode, not from Start episode "
            "(without --ui a recording starts at once)"
        )
    duration = a.duration
    task = a.task or "pick_cube"
    if a.policy and a.task is None:  # the task the run was trained on (its config.json names it, since 2026-12-22)
        from learning.online import run_task

        task = run_task(a.policy) or task
    horizon = a.horizon
    if a.replay:
        from teleop.record.reader import session_metadata

        meta = session_metadata(a.replay)
        recorded = meta.get("task")
        try:
            held = json.loads(meta.get("devices") or "{}").get("horizon")
        except (ValueError, AttributeError):
            held = None
        if horizon is None and isinstance(held, str) and held.isdigit():  # (the episodes' ends as recorded)
            horizon = int(held)
        if recorded and a.task is None:
            task = recorded
        elif recorded and a.task != recorded:
            raise WhirlError(f"{a.replay} was recorded on {recorded}: replay it there (--task {recorded} or no --task)")
    if a.replay and duration is None:
        from teleop.replay import open_replay

        duration = open_replay(a.replay)[3]  # (the recording's span: its 20 Hz steps, no more)
    cfg = TeleopRunConfig(
        devices=_devices_config(a),
        task=task,
        method=a.method,
        calibration=a.calibration,
        scripted=a.scripted,
        duration_s=duration,
        horizon=horizon,
        realtime_priority=a.rt_priority,
        cpu_affinity=None if a.cpu is None else (a.cpu,),
        record=a.record,
        policy=a.policy,
        learn=a.learn,
    )
    if a.ui:
        from teleop.ui.mirror import MirrorConfig
        from teleop.ui.run import UIRunConfig, UISession, run_with_ui

        ui = UIRunConfig(mirror=MirrorConfig(host=a.ui_host, port=a.ui_port), record_on_start=a.record_on_start)

        def announce(session: UISession) -> None:
            print(f"whirl teleop: open {session.app.url}", flush=True)

        report = run_with_ui(cfg, ui, on_ready=announce)
    else:
        report = run_teleop(cfg)
    print(report.format())
    if a.json:
        Path(a.json).write_text(json.dumps(report.timing | {"takeovers": report.takeovers}, indent=2) + "\n")
    return 0 if not report.stopped_by.startswith("error") else 1


def _cmd_bench_loop(a: argparse.Namespace) -> int:
    from tools import teleop_run as T

    cameras = _cameras_arg(a.cameras)
    settings = {
        "duration": a.duration, "bare": a.bare, "rt_priority": a.rt_priority, "cameras": list(cameras),
        "camera_device": a.camera_device if cameras else "sim",  # (no camera: the device is no setting of the run)
    }  # fmt: skip
    base = read_baseline(a.compare, "loop", {"loop": dict}, settings, T.legacy_loop_settings)
    result = T.bench_loop(a.duration, a.bare, a.rt_priority, cameras, a.camera_device)
    t = result["loop"]
    print(
        f"loop {t['ticks']} ticks at {t['rate_hz']:.0f} Hz over {a.duration:.0f} s: period error p50 "
        f"{t['period_error_ms_p50']:.3f} ms p99 {t['period_error_ms_p99']:.3f} ms, overruns {t['overruns']} "
        f"(20 Hz steps lost {t['skipped_control_deadlines']}); "
        f"glove-to-command p50 {t['glove_to_command_ms_p50']:.3f} ms p99 {t['glove_to_command_ms_p99']:.3f} ms; "
        f"tick work p50 {t['tick_work_ms_p50']:.3f} ms p99 {t['tick_work_ms_p99']:.3f} ms; "
        f"takeovers {result['takeovers']}; scheduler {result['scheduler']}"
    )
    if result["bare_pacing"] is not None:
        b = result["bare_pacing"]
        print(
            f"bare pacing (no work, {a.bare:.0f} s, the machine's own jitter): period error p50 "
            f"{b['period_error_ms_p50']:.3f} ms p99 {b['period_error_ms_p99']:.3f} ms max "
            f"{b['period_error_ms_max']:.3f} ms, {b['late_over_2ms']} ticks late > 2 ms"
        )
    return _bench_outputs(a, "loop", result, base, T.compare_loop, settings, T.legacy_loop_settings)


def _cmd_sessions_info(a: argparse.Namespace) -> int:
    from teleop.record.repair import format_info, info

    d = info(a.file)
    print(json.dumps(d, indent=2) if a.json else format_info(d))
    return 0


def _cmd_sessions_verify(a: argparse.Namespace) -> int:
    from teleop.record.repair import verify

    problems = verify(a.file)
    for p in problems:
        print(f"{a.file}: {p}")
    if not problems:
        print(f"{a.file}: ok")
    return 1 if problems else 0


def _cmd_sessions_recover(a: argparse.Namespace) -> int:
    from teleop.record.repair import recover

    rep = recover(a.file, a.output)
    assert rep.scan is not None
    for p in rep.scan.problems:
        print(f"{a.file}: {p}")
    print(f"recovered {rep.messages} messages ({rep.scan.bad_chunks} corrupt chunks skipped) -> {rep.output}")
    return 0


def _cmd_bench_record(a: argparse.Namespace) -> int:
    from tools import bench_record as B

    cameras = _cameras_arg(a.cameras)
    settings = {"seconds": a.seconds, "kills": a.kills, "cameras": list(cameras)}
    keys = dict.fromkeys(("loop_without_recording", "loop_with_recording", "kills"), dict)
    base = read_baseline(a.compare, "record", keys, settings, B.legacy_settings)
    result = B.run(a.seconds, a.kills, cameras=cameras)
    print(B.format_result(result))
    return _bench_outputs(a, "record", result, base, B.compare, settings, B.legacy_settings)


def _cmd_synergies_fit(a: argparse.Namespace) -> int:
    from tools.train import synergies_fit

    basis = synergies_fit(a.sessions, a.k, a.output)
    ratio = np.round(basis.explained_ratio, 3).tolist()
    print(f"synergy basis K={a.k} -> {a.output}; explained variance ratio {ratio}")
    return 0


def _cmd_train_prior(a: argparse.Namespace) -> int:
    from tools.train import train_prior

    cams, hide = _cameras_arg(a.cameras), _cameras_arg(a.hide)
    _, losses = train_prior(a.sessions, a.output, a.steps, a.seed, cams, hide, a.chunk, a.demo_outcomes)
    print(f"prior: {len(losses)} steps, L1 {losses[0]:.4f} -> {losses[-1]:.4f} -> {a.output}")
    return 0


def _cameras_arg(text: str | None) -> tuple[str, ...]:
    """`--cameras wrist,front` -> ("wrist", "front"); None -> ()."""
    return tuple(c for c in (text or "").split(",") if c)


def _cmd_train(a: argparse.Namespace) -> int:
    from tools.train import train

    if a.train_command == "prior":
        return _cmd_train_prior(a)
    if not a.sessions or not a.output:
        raise WhirlError("whirl train needs --sessions DIR and --output RUN (or the `prior` subcommand)")
    out = train(
        a.sessions, a.demos, a.method, a.steps, a.output, a.seed, a.resume, prior_steps=a.prior_steps,
        precision=a.precision, cameras=_cameras_arg(a.cameras), image_pool=a.image_pool,
        prior_hide=_cameras_arg(a.prior_hide), prior_chunk=a.prior_chunk, demo_outcomes=a.demo_outcomes,
    )  # fmt: skip
    print(json.dumps(out, indent=2))
    return 0


def _cmd_bench_ui(a: argparse.Namespace) -> int:
    from tools.bench_ui import compare, format_result, legacy_settings, run

    settings = {"seconds": a.seconds, "tabs": a.tabs, "no_pin": a.no_pin}
    keys = dict.fromkeys(("loop_with_tabs", "loop_ui_server_only"), dict)
    base = read_baseline(a.compare, "ui", keys, settings, legacy_settings)
    result = run(a.seconds, a.tabs, pinned=not a.no_pin)
    print(format_result(result))
    return _bench_outputs(a, "ui", result, base, compare, settings, legacy_settings)


def _cmd_bench_learner(a: argparse.Namespace) -> int:
    from tools.train import bench_learner, compare_bench, format_bench, legacy_bench_settings

    settings = {"steps": a.steps, "cameras": a.cameras}  # (--precision: runs are paired by their precision)
    base = read_baseline(a.compare, "learner", {"runs": list}, settings, legacy_bench_settings)
    result = bench_learner(a.steps, a.precision, a.cameras)
    print(format_bench(result))
    return _bench_outputs(a, "learner", result, base, compare_bench, settings, legacy_bench_settings)


def _cmd_glove_synth(a: argparse.Namespace) -> int:
    from retarget.synthetic_glove import HumanHand, SyntheticGlove

    if not (math.isfinite(a.seconds) and a.seconds >= 1.0 / 120.0 and a.seconds <= 3600.0):
        raise WhirlError(f"--seconds must be from 1/120 (one frame at 120 Hz) to 3600, got {a.seconds}")
    glove = SyntheticGlove(HumanHand().scaled(a.hand_scale), seed=a.seed)
    traj = glove.demo(a.seconds) if a.motion == "demo" else glove.hold(a.motion, a.seconds)
    print(f"{a.motion}: {len(traj)} frames -> {traj.save(a.output)}")
    return 0


def _cmd_demos(a: argparse.Namespace) -> int:
    from tools.sim_session import record_demos

    rep = record_demos(
        a.task, a.n, a.output, seed=a.seed, max_episodes=a.max_episodes, cameras=_cameras_arg(a.cameras),
        task_state=not a.no_task_state,
    )  # fmt: skip
    print(json.dumps(rep.summary(), indent=2))
    return 0 if rep.successes >= a.n else 1


def _seed(text: str) -> int:
    """A random seed: an integer >= 0 (numpy's generators take no negative one)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a seed is an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"a seed is an integer >= 0, got {value}")
    return value


def _int_tuple(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, e.g. 0,4; got {text!r}") from None


def _cmd_experiment_ladder(a: argparse.Namespace) -> int:
    from learning.precision import resolve_bf16
    from tools.experiment import LadderConfig, quick, run_ladder

    if a.fp32 and a.precision not in ("auto", "fp32"):  # (it silently overrode the other)
        raise WhirlError(f"--fp32 is --precision fp32: give one, not --precision {a.precision} with it")
    budget = {  # the flags given (None: not given; --quick fills those, the config's defaults the rest)
        k: v for k, v in (("seeds", a.seeds), ("steps", a.steps), ("demos", a.demos), ("prior_steps", a.prior_steps),
                          ("eval_episodes", a.eval_episodes), ("horizon", a.horizon)) if v is not None
    }  # fmt: skip
    cfg = LadderConfig(
        task=a.task, **budget, ablations=a.ablations, jobs=a.jobs, first_seed=a.first_seed,
        methods=tuple(a.methods) if a.methods else None, bf16=resolve_bf16("fp32" if a.fp32 else a.precision),
        alpha_arm=a.alpha_arm, alpha_hand=a.alpha_hand, penalty_anneal=a.penalty_anneal,
        penalty_anneal_start=a.penalty_anneal_start, arm_scale=a.arm_scale,
        arm_mode=a.arm_mode, carry_keep=a.carry_keep, prior_relative=a.prior_targets == "flange",
        prior_objects=a.prior_objects, object_mass_scale=a.object_mass, updates_per_step=a.updates_per_step,
        cameras=_cameras_arg(a.cameras), task_state=not a.no_task_state, prior_hide=_cameras_arg(a.prior_hide),
    )  # fmt: skip
    if a.quick:
        cfg = quick(cfg, keep=frozenset(budget))
    report = run_ladder(cfg, a.output, command=["whirl", *sys.argv[1:]])
    print((Path(a.output) / "report.md").read_text())
    return 0 if report["success"] else 1


def _cmd_experiment_prior_spread(a: argparse.Namespace) -> int:
    from tools.prior_spread import prior_spread

    prior_spread(a.output, a.fits, a.jobs)
    return 0


def _cmd_experiment_residual_parts(a: argparse.Namespace) -> int:
    from tools.residual_parts import residual_parts

    for r in residual_parts(a.output, tuple(a.methods or ()), a.jobs)["cells"]:
        print(f"{r['method']} seed {r['seed']} {r['variant']}: {r['successes']}/{r['episodes']}")
    return 0


def _cmd_experiment_intervention_head(a: argparse.Namespace) -> int:
    from tools.intervention_head import GREEDY_STEPS, intervention_head

    if a.steer_steps is not None and not a.steer:
        raise WhirlError("--steer-steps sets the steered rollouts' Adam steps: give it with --steer N (N > 0)")
    steps = GREEDY_STEPS if a.steer_steps is None else a.steer_steps
    intervention_head(a.output, a.episodes, a.horizon, a.jobs, a.steer, steps)
    return 0


def _cmd_experiment_placebo(a: argparse.Namespace) -> int:
    from tools.placebo import placebo

    for r in placebo(a.output, a.draws, a.jobs, a.arm, a.synergy)["draws"]:
        print(f"placebo seed {r['seed']} draw {r['draw']}: {r['successes']}/{r['episodes']}")
    return 0


def _cmd_experiment_evaluate(a: argparse.Namespace) -> int:
    from tools.evaluate import evaluate_run

    r = evaluate_run(a.policy, a.episodes, a.seed, a.task, a.horizon)
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=2))
    lo, hi = r["wilson95"]
    print(
        f"{r['run']} ({r['method']}, {r['task']}, cameras {r['cameras'] or 'none'}, task state {r['task_state']}): "
        f"{r['successes']}/{r['episodes']} (Wilson 95% {lo:.2f}-{hi:.2f}); steps without a camera frame "
        f"{r['steps_without_image']}, held {r['policy_no_action']}"
    )
    return 0


def _cmd_experiment_squeeze(a: argparse.Namespace) -> int:
    from tools.squeeze import squeeze

    for r in squeeze(a.output, tuple(a.levels), a.jobs, a.hidden)["rows"]:
        tag = " hidden" if r.get("hidden") else ""
        print(f"squeeze seed {r['seed']} level {r['level']}{tag}: {r['successes']}/{r['episodes']}")
    return 0


def _cmd_experiment_report(a: argparse.Namespace) -> int:
    from tools.ladder_report import rewrite_report

    rewrite_report(Path(a.output))
    print((Path(a.output) / "report.md").read_text())
    return 0


def _cmd_experiment_pool(a: argparse.Namespace) -> int:
    from tools.ladder_pool import ladder_pool, pool_lines

    result = ladder_pool(a.folders, a.method, a.against)
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=1))
    print("\n".join(pool_lines(result)))
    return 0


def _cmd_experiment_diagnose(a: argparse.Namespace) -> int:
    from tools.ladder_diagnose import diagnose

    diagnose(a.output)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="whirl", description="Dexterous teleoperation and HIL RL toolkit.")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("retarget", help="offline batch retargeting of a glove trajectory (.npz)")
    r.add_argument("--input", required=True, help="glove trajectory .npz (t, ergonomics, tips)")
    r.add_argument("--calibration", help="calibration JSON (default: the nominal one shipped with whirl)")
    r.add_argument("--method", choices=METHODS, default="hybrid")
    r.add_argument("--output", required=True, help="output .npz with q (T, 16) [rad], ok (T,) and t (T,) [s]")
    r.set_defaults(func=_cmd_retarget)

    c = sub.add_parser("calibrate", help="glove-to-LEAP calibration (no subcommand: the browser wizard)")
    from calibration.ui.cli import add_arguments as _calibrate_ui_args
    from calibration.ui.cli import run as _calibrate_ui_run

    _calibrate_ui_args(c)
    c.set_defaults(func=_calibrate_ui_run)
    csub = c.add_subparsers(dest="calibrate_command", required=False)
    f = csub.add_parser("fit", help="fit from three held postures, headless")
    for posture in ("open", "half", "closed"):
        f.add_argument(f"--{posture}", required=True, help=f"glove trajectory .npz holding the {posture} posture")
    f.add_argument("--output", required=True, help="calibration JSON to write")
    f.add_argument("--operator", default="operator", help="the calibration's name (default operator)")
    f.set_defaults(func=_cmd_calibrate_fit)

    b = sub.add_parser("bench", help="benchmarks (JSON output)")
    bsub = b.add_subparsers(dest="bench_command", required=True)
    br = bsub.add_parser("retarget", help="per-method latency and accuracy")
    br.add_argument("--input", help="glove trajectory .npz (default: the built-in reachable synthetic one)")
    br.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    br.add_argument("--no-peer", action="store_true", help="skip dex-retargeting even where installed")
    br.add_argument("--dex-urdf", help="LEAP URDF for dex-retargeting (default $WHIRL_SHARED/urdf/leap_hand/...)")
    br.add_argument("--unit-ablation", action="store_true", help="add hybrid_m: thumb residual in metres, not cm")
    br.add_argument("--json", help="write the result JSON here")
    _baseline_args(br, "retarget")
    br.set_defaults(func=_cmd_bench_retarget)

    bl = bsub.add_parser("loop", help="120 Hz loop timing with the simulator and stand-in devices")
    bl.add_argument("--duration", type=float, default=60.0, help="seconds (default 60)")
    bl.add_argument(
        "--bare", type=float, default=15.0, help="seconds of work-free pacing to compare (default 15; 0: none)"
    )
    bl.add_argument("--rt-priority", type=int, help="SCHED_FIFO priority for the loop thread (root/CAP_SYS_NICE)")
    bl.add_argument("--cameras", metavar="NAMES", help="camera streams too, e.g. wrist,front (default none)")
    bl.add_argument(
        "--camera-device", choices=["sim", "emulated"], default="sim",
        help="the simulator's cameras, or the RealSense driver on its SDK stand-in",
    )  # fmt: skip
    bl.add_argument("--json", help="write the result JSON here")
    _baseline_args(bl, "loop")
    bl.set_defaults(func=_cmd_bench_loop)

    bln = bsub.add_parser("learner", help="WHIRL and residual_rl update rates (paper sizes, batch 128)")
    bln.add_argument("--steps", type=int, default=100, help="timed updates per run (default 100)")
    bln.add_argument(
        "--precision", choices=["auto", "both", "bf16", "fp32"], default="auto",
        help="auto: fp32, and bf16 where the CPU has it in hardware (emulated bf16 is ~60x slower)",
    )  # fmt: skip
    bln.add_argument(
        "--cameras", type=int, default=0, help="the critic encoder also sees N camera images (learning.images)"
    )
    bln.add_argument("--json", help="write the result JSON here")
    _baseline_args(bln, "learner")
    bln.set_defaults(func=_cmd_bench_learner)

    bui = bsub.add_parser("ui", help="loop timing with the live mirror open in headless Chromium tabs")
    bui.add_argument("--seconds", type=float, default=10.0, help="each loop run (default 10)")
    bui.add_argument("--tabs", type=int, default=2, help="browser tabs with the mirror open (default 2)")
    bui.add_argument("--no-pin", action="store_true", help="leave loop and browser on any CPU")
    bui.add_argument("--json", help="write the result JSON here")
    _baseline_args(bui, "ui")
    bui.set_defaults(func=_cmd_bench_ui)

    bre = bsub.add_parser("record", help="recording cost, SIGKILL loss, read speed")
    bre.add_argument(
        "--seconds", type=float, default=30.0, help="each loop run, without and with recording (default 30)"
    )
    bre.add_argument("--kills", type=int, default=20, help="recording subprocesses killed with SIGKILL (default 20)")
    bre.add_argument("--cameras", metavar="NAMES", help="the simulator's cameras too, e.g. wrist,front (recorded)")
    bre.add_argument("--json", help="write the result JSON here")
    _baseline_args(bre, "record")
    bre.set_defaults(func=_cmd_bench_record)

    t = sub.add_parser("teleop", help="run the teleoperation loop (default: simulator + stand-in devices)")
    t.add_argument("--robot", choices=["sim", "real"], default="sim")
    t.add_argument("--glove", choices=["standin", "real"], default="standin")
    t.add_argument("--glove-address", default="tcp://127.0.0.1:8000", help="the Manus bridge's PUSH endpoint")
    t.add_argument("--glove-bind", action="store_true", help="bind instead of connect (when the bridge connects)")
    t.add_argument("--glove-format", default="auto", choices=["auto", "ergonomics_csv", "skeleton_csv", "msgpack"])
    t.add_argument("--spacemouse", choices=["standin", "real"], default="standin")
    t.add_argument("--spacemouse-path", help="/dev/hidraw* of the SpaceMouse (default: the first one found)")
    t.add_argument("--pedal", choices=["standin", "real"], default="standin")
    t.add_argument("--pedal-device", help="/dev/input/by-id/...-event-kbd of the pedal")
    t.add_argument("--pedal-key", default="KEY_B")
    t.add_argument("--pedal-mode", choices=["momentary", "toggle"], default="momentary")
    t.add_argument("--hand-port", default="/dev/ttyUSB0", help="real robot: the LEAP Hand's serial port")
    t.add_argument("--franka-host", default="172.16.0.2", help="real robot: the FR3's FCI address")
    t.add_argument("--meshes", choices=["primitive", "menagerie"], default="primitive", help="simulator models")
    t.add_argument(
        "--task",
        default=None,
        help="workspace and reset from the paper's tab:workspace (default: pick_cube, or the --replay session's "
        "or the --policy run's own)",
    )
    t.add_argument("--method", choices=METHODS, default="hybrid")
    t.add_argument("--calibration", help="operator calibration JSON (default: nominal)")
    t.add_argument("--scripted", action="store_true", help="a scripted operator works the stand-ins")
    t.add_argument("--duration", type=float, help="seconds (default: until Ctrl-C)")
    t.add_argument("--horizon", type=int, help="episode length in 20 Hz steps (default: the task's, tab:workspace)")
    t.add_argument("--rt-priority", type=int, help="SCHED_FIFO priority for the loop thread (root/CAP_SYS_NICE)")
    t.add_argument("--cpu", type=int, help="pin the loop thread to this CPU (keep the browser on the others)")
    t.add_argument("--policy", metavar="RUN", help="a `whirl train` run folder drives AUTONOMOUS (default: scripted)")
    t.add_argument("--learn", action="store_true", help="with --policy: keep training online, save into RUN")
    t.add_argument("--ui", action="store_true", help="live mirror + virtual devices in the browser (viser)")
    t.add_argument("--ui-host", default="127.0.0.1", help="address the UI binds (default loopback only)")
    t.add_argument(
        "--ui-port",
        type=int,
        default=8080,
        help="UI port (0: any free port; a busy one: the next free one, the printed URL says which)",
    )
    t.add_argument("--record-on-start", action="store_true", help="with --ui --record: record from the start")
    t.add_argument("--replay", metavar="FILE", help="feed a recorded session's glove, SpaceMouse and pedal back")
    t.add_argument(
        "--cameras", help="camera streams to record, e.g. wrist,front (default with --record in the simulator), or none"
    )
    t.add_argument("--camera-fps", type=float, default=30.0)
    t.add_argument(
        "--camera-device", choices=CAMERA_CHOICES, default="auto",
        help="sim: the simulator's cameras; realsense: RealSense devices; emulated: the RealSense driver on its SDK "
        "stand-in (test patterns); auto: sim with --robot sim, realsense with --robot real",
    )  # fmt: skip
    t.add_argument(
        "--camera-serial", action="append", metavar="NAME=SERIAL",
        help="a RealSense camera by serial number, e.g. wrist=230322270000 (repeat per camera)",
    )  # fmt: skip
    t.add_argument("--camera-size", default="640x480", help="RealSense color stream WIDTHxHEIGHT [px]")
    t.add_argument("--record", metavar="DIR", help="record the session (one MCAP file) into DIR")
    t.add_argument("--json", help="write the timing statistics here")
    t.set_defaults(func=_cmd_teleop)

    ca = sub.add_parser("cameras", help="camera devices")
    casub = ca.add_subparsers(dest="cameras_command", required=True)
    cal = casub.add_parser("list", help="connected RealSense devices: serial, name, firmware, color profiles")
    cal.add_argument("--emulated", action="store_true", help="list the SDK stand-in's virtual D405 and D435")
    cal.add_argument("--json", action="store_true", help="print JSON")
    cal.set_defaults(func=_cmd_cameras_list)

    se = sub.add_parser("sessions", help="recorded session files (MCAP)")
    ssub = se.add_subparsers(dest="sessions_command", required=True)
    si = ssub.add_parser("info", help="streams, rates, episodes, takeovers, duration")
    si.add_argument("file")
    si.add_argument("--json", action="store_true", help="print JSON")
    si.set_defaults(func=_cmd_sessions_info)
    sv = ssub.add_parser(
        "verify", help="exit 0 if the file is whole, else say what is wrong (exit 1); exit 2 if it cannot be opened"
    )
    sv.add_argument("file")
    sv.set_defaults(func=_cmd_sessions_verify)
    sr = ssub.add_parser("recover", help="rebuild a valid file from every complete message of a damaged one")
    sr.add_argument("file")
    sr.add_argument("--output", required=True)
    sr.set_defaults(func=_cmd_sessions_recover)

    sy = sub.add_parser("synergies", help="hand synergy basis")
    sysub = sy.add_subparsers(dest="synergies_command", required=True)
    syf = sysub.add_parser("fit", help="PCA of demonstrated hand postures")
    syf.add_argument("--sessions", nargs="+", required=True, help="session files or folders")
    syf.add_argument("--k", type=int, default=3)
    syf.add_argument("--output", required=True)
    syf.set_defaults(func=_cmd_synergies_fit)

    from learning.config import DEMO_OUTCOMES
    from learning.config import METHODS as LEARN_METHODS

    tr = sub.add_parser("train", help="train from recorded sessions (subcommand prior: the behaviour prior)")
    tr.add_argument("--sessions", nargs="+", help="session files or folders")
    tr.add_argument(
        "--demos", nargs="+",
        help="demonstration sessions (default: the `whirl demos` recordings among --sessions, else --sessions)",
    )  # fmt: skip
    tr.add_argument(
        "--demo-outcomes", choices=list(DEMO_OUTCOMES), default="auto",
        help="the demonstration episodes fit (auto: the successes where the demonstrations are all `whirl demos` "
        "recordings, else every episode)",
    )  # fmt: skip
    tr.add_argument("--method", choices=list(LEARN_METHODS), default="whirl", help="default whirl")
    tr.add_argument("--steps", type=int, default=1000, help="learner updates (default 1000; --resume: the total)")
    tr.add_argument("--prior-steps", type=int, help="behaviour-prior fitting steps (default 2000, PriorConfig.steps)")
    tr.add_argument("--prior-chunk", type=int, help="actions per prior prediction, H (default 10: 0.5 s at 20 Hz)")
    tr.add_argument("--seed", type=_seed, default=0)
    tr.add_argument("--resume", action="store_true", help="continue the run in --output")
    tr.add_argument(
        "--precision", choices=["auto", "bf16", "fp32"], default="auto",
        help="the learner's matmuls (auto: bf16 compute copies only with hardware bf16, AMX / AVX-512 BF16)",
    )  # fmt: skip
    tr.add_argument(
        "--cameras", metavar="NAMES",
        help="the prior and the critic encoder also see these recorded camera streams, e.g. wrist,front "
        "(default: the state alone)",
    )  # fmt: skip
    tr.add_argument(
        "--image-pool", choices=["flatten", "keypoints"], default="flatten",
        help="with --cameras: the conv features read whole, or as one keypoint per channel (spatial softmax)",
    )  # fmt: skip
    tr.add_argument(
        "--prior-hide", metavar="GROUPS",
        help="observation groups the prior does not see, e.g. arm_dq (of arm_q, arm_dq, flange_pos, flange_xy, "
        "flange_z, flange_rot, hand_q, task_state)",
    )  # fmt: skip
    tr.add_argument("--output", help="run folder")
    tr.set_defaults(func=_cmd_train, train_command=None)
    trsub = tr.add_subparsers(dest="train_command", required=False)
    trp = trsub.add_parser("prior", help="fit the frozen behaviour prior")
    trp.add_argument("--sessions", nargs="+", required=True)
    trp.add_argument("--output", required=True)
    trp.add_argument("--steps", type=int, help="fitting steps (default 2000, PriorConfig.steps)")
    trp.add_argument("--seed", type=_seed, default=0)
    trp.add_argument("--cameras", metavar="NAMES", help="the prior also sees these recorded camera streams")
    trp.add_argument("--hide", metavar="GROUPS", help="observation groups the prior does not see, e.g. arm_dq")
    trp.add_argument("--chunk", type=int, help="actions per prior prediction, H (default 10: 0.5 s at 20 Hz)")
    trp.add_argument(
        "--demo-outcomes", choices=list(DEMO_OUTCOMES), default="auto",
        help="the episodes fit (auto: the successes where every session is a `whirl demos` recording, else all)",
    )  # fmt: skip
    trp.set_defaults(func=_cmd_train_prior)

    from teleop.workspace import SIMULATED_TASKS

    dm = sub.add_parser("demos", help="record demonstrations: a scripted expert teleoperates the simulator")
    dm.add_argument("--task", choices=list(SIMULATED_TASKS), default="pick_cube")
    dm.add_argument("--n", type=int, default=20, help="successful demonstrations to record (default 20)")
    dm.add_argument("--max-episodes", type=int, help="give up after this many episodes (default 2n)")
    dm.add_argument("--seed", type=_seed, default=0)
    dm.add_argument("--output", required=True, help="folder for the session file (MCAP)")
    dm.add_argument(
        "--cameras", metavar="NAMES", help="also render and record these simulator cameras, e.g. wrist,front"
    )
    dm.add_argument(
        "--no-task-state", action="store_true",
        help="observations without the task state (the robot's 36 entries, as on a rig without an object pose)",
    )  # fmt: skip
    dm.set_defaults(func=_cmd_demos)

    ex = sub.add_parser("experiment", help="simulated HIL experiments")
    exsub = ex.add_subparsers(dest="experiment_command", required=True)
    la = exsub.add_parser("ladder", help="bc -> resfit -> residual_rl -> whirl on several seeds, then the report")
    la.add_argument("--task", choices=list(SIMULATED_TASKS), default="pick_cube")
    la.add_argument("--seeds", type=int, help="default 3 (--quick: 1)")
    la.add_argument("--first-seed", type=_seed, default=0)
    la.add_argument("--steps", type=int, help="online transitions per (seed, method); default 8000 (--quick: 60)")
    la.add_argument(
        "--demos",
        type=int,
        help="per seed (default: 20; pull_drawer and long_horizon 15: with 20 the drawer's prior is perfect; "
        "--quick: 2)",
    )
    la.add_argument("--prior-steps", type=int, help="default 2000 (--quick: 64)")
    la.add_argument(
        "--eval-episodes", type=int, help="default: 30 (pick tasks), 20 (pull_drawer, long_horizon); --quick: 2"
    )
    la.add_argument("--ablations", action="store_true", help="also whirl_ai0 (alpha_i = 0)")
    la.add_argument(
        "--updates-per-step", type=int, default=1, metavar="U",
        help="learner updates per online transition (the update-to-data ratio; default 1, the paper's)",
    )  # fmt: skip
    la.add_argument("--methods", nargs="+", choices=list(LEARN_METHODS), help="run only these methods")
    la.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    la.add_argument(
        "--precision", choices=["auto", "bf16", "fp32"], default="auto",
        help="the learner's matmuls: bf16 compute copies or fp32 (auto: bf16 only with hardware bf16, AMX / AVX-512)",
    )  # fmt: skip
    la.add_argument("--fp32", action="store_true", help="the same as --precision fp32 (with another: refused)")
    la.add_argument("--alpha-arm", type=float, help="residual L2 penalty weight on the arm (default: config)")
    la.add_argument("--alpha-hand", type=float, help="residual L2 penalty weight on the synergies (default: config)")
    la.add_argument("--penalty-anneal", type=int, help="the residual penalties fall to 0 over this many updates")
    la.add_argument(
        "--penalty-anneal-start", type=int, metavar="N",
        help="the anneal begins after N updates at full weight (default 0; the paper anneals once execution is stable)",
    )  # fmt: skip
    la.add_argument(
        "--arm-scale", type=float, help="the arm residual's full scale [m | rad] (default: the paper's 1.5e-3)"
    )
    la.add_argument(
        "--arm-mode", choices=["offset", "increment"],
        help="the arm residual: an offset of the prior's target, or a per-step increment of the offset the arm "
        "carries (default: offset)",
    )  # fmt: skip
    la.add_argument(
        "--carry-keep", type=float, help="increment arm residual: share of the carried offset kept per step (default 1)"
    )
    la.add_argument(
        "--prior-targets", choices=["flange", "absolute"], default="flange",
        help="the behaviour prior's arm targets: relative to the flange, seeing the object's offset from it "
        "(default), or absolute (the ladders before 2026-12-17)",
    )  # fmt: skip
    la.add_argument(
        "--prior-objects", type=_int_tuple, metavar="I[,I...]",
        help="with flange targets: where in the task state the positions the prior measures from the flange "
        "start (default: the task's, e.g. long_horizon 0,4: handle and cube; the ladders before 2026-12-18: 0)",
    )  # fmt: skip
    la.add_argument(
        "--object-mass", type=float, default=1.0, metavar="X",
        help="pick tasks: the object in training and evaluation weighs X times the demonstrations' one "
        "(a deployment shift the residual has to make up; default 1)",
    )  # fmt: skip
    la.add_argument(
        "--cameras", metavar="NAMES",
        help="simulator cameras rendered in lockstep in every session, which the prior and the critic encoder also "
        "see, e.g. wrist,front (default: none, the state vector alone)",
    )  # fmt: skip
    la.add_argument(
        "--no-task-state", action="store_true",
        help="observations of the robot alone, without the task state (as on a rig without an object pose)",
    )  # fmt: skip
    la.add_argument(
        "--prior-hide", metavar="GROUPS",
        help="observation groups the prior does not see, e.g. arm_q,arm_dq,flange_rot,flange_xy (see whirl train)",
    )  # fmt: skip
    la.add_argument(
        "--horizon", type=int, metavar="STEPS",
        help="training and evaluation episodes' length in 20 Hz steps (default: the task's, e.g. pick_cube 300; "
        "--quick: 100)",
    )  # fmt: skip
    la.add_argument("--quick", action="store_true", help="a tiny budget (CI smoke test) for the budget flags not given")
    la.add_argument("--output", required=True)
    la.set_defaults(func=_cmd_experiment_ladder)
    dg = exsub.add_parser("diagnose", help="a ladder's critics: which way do they push each residual? (diagnose.json)")
    dg.add_argument("--output", required=True, help="the ladder's output folder")
    dg.set_defaults(func=_cmd_experiment_diagnose)
    ps = exsub.add_parser(
        "prior-spread", help="refit each seed's prior with other fit seeds and evaluate each (prior_spread.json)"
    )
    ps.add_argument("--output", required=True, help="the ladder's output folder")
    ps.add_argument("--fits", type=int, default=6, help="fit seeds 0 .. fits-1 per prepared seed")
    ps.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ps.set_defaults(func=_cmd_experiment_prior_spread)
    rp = exsub.add_parser(
        "residual-parts",
        help="evaluate each trained cell with only its arm residual, then only its hand residual (residual_parts.json)",
    )
    rp.add_argument("--output", required=True, help="the ladder's output folder")
    trained = [m for m in LEARN_METHODS if m != "bc"]
    rp.add_argument("--methods", nargs="+", choices=trained, help="default: every trained method there")
    rp.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    rp.set_defaults(func=_cmd_experiment_residual_parts)
    ih = exsub.add_parser(
        "intervention-head",
        help="score each trained world model's p_intv against the operator's takeovers in new HIL rollouts "
        "(intervention_head.json)",
    )
    ih.add_argument("--output", required=True, help="the ladder's output folder")
    ih.add_argument("--episodes", type=int, default=20, help="HIL rollouts per cell")
    ih.add_argument("--horizon", type=int, default=10, help="steps ahead for auc_within (10: 0.5 s)")
    ih.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ih.add_argument(
        "--steer", type=int, default=0,
        help="N: also N HIL rollouts each of the prior, the trained actor and a residual that minimises p_intv",
    )  # fmt: skip
    ih.add_argument(
        "--steer-steps", type=int, default=None,
        help="Adam steps a control step for the greedy residuals of --steer "
        "(default: GREEDY_STEPS of tools/intervention_head.py)",
    )  # fmt: skip
    ih.set_defaults(func=_cmd_experiment_intervention_head)
    pl = exsub.add_parser(
        "placebo", help="each seed's prior plus an untrained random residual of the trained ones' size (placebo.json)"
    )
    pl.add_argument("--output", required=True, help="the ladder's output folder")
    pl.add_argument("--draws", type=int, default=3, help="random residuals (init seeds) per prepared seed")
    pl.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    pl.add_argument("--arm", type=float, help="arm residual use to match, fraction of full scale (default: measured)")
    pl.add_argument("--synergy", type=float, help="synergy residual use to match (default: measured)")
    pl.set_defaults(func=_cmd_experiment_placebo)
    sq = exsub.add_parser(
        "squeeze", help="a pick task's prior with a hand-designed squeeze residual within the paper's scales"
    )
    sq.add_argument("--output", required=True, help="the ladder's output folder")
    sq.add_argument("--levels", type=float, nargs="+", default=[0.5, 1.0], help="fractions of the synergy scale")
    sq.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    sq.add_argument("--hidden", action="store_true", help="show the prior the hand as it would be without the squeeze")
    sq.set_defaults(func=_cmd_experiment_squeeze)
    ev = exsub.add_parser("evaluate", help="a trained run alone in the simulator: N autonomous rollouts, pedal off")
    ev.add_argument("--policy", required=True, metavar="RUN", help="a `whirl train` run folder")
    ev.add_argument("--episodes", type=int, help="rollouts (default 30; 20 for pull_drawer and long_horizon)")
    ev.add_argument("--seed", type=_seed, default=0, help="the rollouts' placements")
    ev.add_argument("--task", choices=list(SIMULATED_TASKS), help="default: the task the run was trained on")
    ev.add_argument("--horizon", type=int, help="episode length in 20 Hz steps (default: the task's)")
    ev.add_argument("--json", help="write the result JSON here")
    ev.set_defaults(func=_cmd_experiment_evaluate)
    po = exsub.add_parser(
        "pool",
        help="several ladder folders pooled into one paired test of two methods: success (McNemar) and final "
        "rho_k (Wilcoxon, sign test) over every seed",
    )
    po.add_argument("folders", nargs="+", help="ladder output folders; a task's seed may come from one only")
    po.add_argument("--method", choices=list(LEARN_METHODS), default="whirl", help="A (default whirl)")
    po.add_argument("--against", choices=list(LEARN_METHODS), default="residual_rl", help="B (default residual_rl)")
    po.add_argument("--json", help="write the result JSON here")
    po.set_defaults(func=_cmd_experiment_pool)
    rr = exsub.add_parser("report", help="rewrite a ladder's report from its cells (keeps its command and versions)")
    rr.add_argument("--output", required=True, help="the ladder's output folder")
    rr.set_defaults(func=_cmd_experiment_report)

    g = sub.add_parser("glove", help="glove utilities")
    gsub = g.add_subparsers(dest="glove_command", required=True)
    gs = gsub.add_parser("synth", help="write a synthetic glove trajectory")
    gs.add_argument(
        "--motion",
        default="demo",
        choices=["demo", "open", "half", "closed", "power", "pinch"],
        help="demo: a scripted sequence of postures with tremor; the others hold that posture (calibration captures)",
    )
    gs.add_argument("--seconds", type=float, default=20.0, help="length at 120 Hz (1/120 to 3600)")
    gs.add_argument("--seed", type=_seed, default=0, help="the tremor and sensor noise (>= 0)")
    gs.add_argument("--hand-scale", type=float, default=1.0, help="the synthetic operator's hand size (1: nominal)")
    gs.add_argument("--output", required=True, help="the .npz file to write")
    gs.set_defaults(func=_cmd_glove_synth)
    return p


def _baseline_args(p: argparse.ArgumentParser, bench: str) -> None:
    p.add_argument(
        "--save", nargs="?", const="", default=None, help=f"store as baseline (default .whirl-bench/{bench}.json)"
    )
    p.add_argument(
        "--compare", nargs="?", const="", default=None, help="compare with a stored baseline (read before the run)"
    )


def _check_result_paths(a: argparse.Namespace) -> None:
    """A bench's --json and --save files, checked before it runs (not after minutes of it)."""
    if isinstance(getattr(a, "json", None), str):
        check_output_file(Path(a.json))
    if isinstance(getattr(a, "save", None), str) and isinstance(getattr(a, "bench_command", None), str):
        check_output_file(baseline_path(a.save, a.bench_command))  # (--save alone: .whirl-bench/<bench>.json)


class SigtermInterrupt(KeyboardInterrupt):
    """SIGTERM to a command that is no experiment: it stops as Ctrl-C stops it (a teleop loop ends cleanly with its
    report and a closed recording; devices are disconnected on the way out). Experiments raise `Terminated`."""


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        _check_result_paths(args)
        with sigterm_raises(SigtermInterrupt):  # (experiments raise `Terminated` within)
            return int(args.func(args))
    except WhirlError as exc:
        print(f"whirl: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # (Ctrl-C or SIGTERM outside a loop that handles it, e.g. while starting up)
        term = isinstance(exc, SigtermInterrupt)
        word = "terminated (SIGTERM)" if term else "interrupted"
        print(f"\nwhirl: {word}", file=sys.stderr)  # (a new line first: a progress bar may hold this one)
        return 128 + int(signal.SIGTERM if term else signal.SIGINT)
    except Terminated:  # (an experiment's SIGTERM: already cleaned up and logged)
        print("whirl: terminated (SIGTERM)", file=sys.stderr)
        return 128 + int(signal.SIGTERM)
    except BrokenPipeError:  # (`whirl ... | head`: the reader left; what is written to files was written first)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # (else the exit's flush raises again)
        return 128 + int(signal.SIGPIPE)


if __name__ == "__main__":
    sys.exit(main())
