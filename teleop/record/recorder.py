"""The session recorder: a `LoopSink` that writes one MCAP file per session without ever blocking the loop.

The loop thread only appends `(channel, t, object)` to a bounded deque (a full queue drops the message
and counts it, per topic; the counts are written to the file). A writer thread turns objects into JSON
(orjson), writes them into small LZ4 chunks and, every `flush_interval_s`, closes the chunk, flushes it
to the OS and (every `fsync_interval_s`) to the disk: a crash, a SIGKILL or a power cut loses at most
about that much. `whirl sessions recover` turns a truncated file back into a valid one.
"""

from __future__ import annotations

import getpass
import json
import os
import platform
import socket
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np
import orjson
from mcap.writer import CompressionType, Writer
from numpy.typing import NDArray

from retarget.errors import ConfigError, WhirlError
from retarget.glove import GloveSample
from teleop.camera import CameraFrame
from teleop.episode import Outcome
from teleop.glove.wire import matrix_to_quat
from teleop.interfaces import ArmState, HandState, PedalState, SpaceMouseState
from teleop.mux import Mode, MuxEvent, Transition
from teleop.record import schema as S
from teleop.record.chunk_index_spill import SpilledChunkIndexes, spill_chunk_indexes
from teleop.sink import LoopSink

_OPT = orjson.OPT_SERIALIZE_NUMPY


def _default(o: object) -> object:
    """What orjson does not take natively: non-contiguous arrays (slices), numpy scalars."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"cannot record a {type(o).__name__}")


_LIBRARY = "whirl"


def software_version() -> str:
    try:
        from importlib.metadata import version

        return version("whirl")
    except Exception:
        return "unknown"


@dataclass(frozen=True)
class RecorderConfig:
    queue_capacity: int = 50_000  # messages (about 30 s of every stream)
    flush_interval_s: float = 0.2  # close the chunk and hand it to the OS at least this often
    fsync_interval_s: float = 0.5  # and to the disk
    chunk_size: int = 256 * 1024  # [bytes] a chunk closes earlier when it reaches this
    compression: Literal["lz4", "zstd", "none"] = "lz4"
    stats_interval_s: float = 1.0

    def __post_init__(self) -> None:
        if self.queue_capacity < 100:
            raise ConfigError(f"queue_capacity must be >= 100, got {self.queue_capacity}")
        if not (0 < self.flush_interval_s <= self.fsync_interval_s):
            raise ConfigError("need 0 < flush_interval_s <= fsync_interval_s")
        if self.compression not in ("lz4", "zstd", "none"):
            raise ConfigError(f"compression must be lz4, zstd or none, got {self.compression!r}")


@dataclass(frozen=True)
class SessionMetadata:
    """What the file says about itself (an MCAP metadata record named `whirl.session`)."""

    task: str
    robot: str  # sim | real
    devices: dict[str, str] = field(default_factory=dict)
    calibration: dict[str, Any] | None = None  # the calibration file's content
    method: str = "hybrid"
    operator: str = ""
    notes: str = ""
    #: What the session is for: "teleop" (a live session), "demonstration" (`whirl demos`; `whirl train`
    #: takes these as the demonstrations), "training" or "evaluation" (experiment runs).
    kind: str = "teleop"

    def record(self, clock_offset_s: float) -> dict[str, str]:
        return {
            "format": S.FORMAT,
            "format_version": str(S.FORMAT_VERSION),
            "software_version": software_version(),
            "task": self.task,
            "robot": self.robot,
            "devices": json.dumps(self.devices, sort_keys=True),
            "calibration": json.dumps(self.calibration, sort_keys=True) if self.calibration is not None else "",
            "retarget_method": self.method,
            "operator": self.operator or getpass.getuser(),
            "notes": self.notes,
            "kind": self.kind,
            "started_at": datetime.now(UTC).isoformat(),
            "clock_offset_s": repr(clock_offset_s),  # wall = monotonic + offset
            "host": socket.gethostname(),
            "python": platform.python_version(),
            "command": " ".join(sys.argv),
        }


def _pose(T: NDArray[np.float64]) -> dict[str, Any]:
    return {"position": T[:3, 3].tolist(), "orientation": matrix_to_quat(T[:3, :3])}


# Encoders: object -> JSON-able dict (run in the writer thread).
def _glove(s: GloveSample) -> dict[str, Any]:
    return {"t": s.t, "ergonomics": s.ergonomics, "tips": s.tips.reshape(15)}


def _spacemouse(s: SpaceMouseState) -> dict[str, Any]:
    return {"t": s.t, "twist": s.twist, "buttons": list(s.buttons)}


def _pedal(s: PedalState) -> dict[str, Any]:
    return {"t": s.t, "pressed": s.pressed, "engaged": s.engaged, "presses": s.presses}


def _hand_state(s: HandState) -> dict[str, Any]:
    return {"t": s.t, "q": s.q, "dq": s.dq, "current_ma": s.current_ma}


def _arm_state(s: ArmState) -> dict[str, Any]:
    return {"t": s.t, "q": s.q, "dq": s.dq, "pose": _pose(s.T_base_ee)}


def _transition(tr: Transition) -> dict[str, Any]:
    return {
        "t": tr.t,
        "episode": tr.episode,
        "step": tr.step,
        "obs": tr.obs,
        "action": tr.action,
        "prior_action": tr.prior_action,
        "policy_action": tr.policy_action,
        "reward": tr.reward,
        "done": tr.done,
        "truncated": tr.truncated,
        "label": tr.label,
        "label_available": tr.label_available,
        "mode": tr.mode.value,
        "clamped": tr.clamped,
    }


def _event(ev: MuxEvent) -> dict[str, Any]:
    return {"t": ev.t, "kind": ev.kind, "q_hand": ev.q_hand, "detail": ev.detail}


class RecordingError(WhirlError):
    """A session file cannot be created (its folder is not one, is read-only, or the file already exists)."""


def session_path(directory: str | Path, task: str) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path(directory) / f"session-{stamp}-{task}-{os.getpid()}.mcap"


class SessionRecorder(LoopSink):
    def __init__(self, path: str | Path, metadata: SessionMetadata, config: RecorderConfig | None = None) -> None:
        self.path = Path(path)
        self.metadata = metadata
        self.config = c = config or RecorderConfig()
        self._q: deque[tuple[str, float, Any]] = deque()
        self._cap = c.queue_capacity
        self.dropped: dict[str, int] = {}
        self.written: dict[str, int] = {}
        self.high_water = 0
        self._last_t: float | None = None  # the t of the latest loop message written (`_stats_t`)
        self._stop = threading.Event()
        self._wake = threading.Event()  # set by the loop after each tick: write while it sleeps
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None  # the writer thread's, which ended it
        self._error_told = False  # `failure()` has named it to the loop: `stop()` does not raise it again
        self._chunk_indexes: SpilledChunkIndexes | None = None
        self._clock_offset = time.time() - time.monotonic()
        self._encoders: dict[str, Any] = {
            S.GLOVE.topic: _glove,
            S.SPACEMOUSE.topic: _spacemouse,
            S.PEDAL.topic: _pedal,
            S.HAND_COMMAND.topic: lambda o: {"t": o[0], "q": o[1]},
            S.HAND_STATE.topic: _hand_state,
            S.ARM_COMMAND.topic: lambda o: {"t": o[0], "pose": _pose(o[1])},
            S.ARM_STATE.topic: _arm_state,
            S.POLICY_ACTION.topic: lambda o: {"t": o[0], "action": o[1], "prior_action": o[2]},
            S.OPERATOR_ACTION.topic: lambda o: {"t": o[0], "action": o[1]},
            S.TRANSITION.topic: _transition,
            S.EPISODE.topic: lambda o: o,
            S.EVENT.topic: _event,
            S.RECORDER.topic: lambda o: o,
        }
        self._last_pedal: tuple[bool, bool] | None = None

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> SessionRecorder:
        if self._thread is not None:
            return self
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "xb")  # closed by the writer thread
        except OSError as exc:
            raise RecordingError(f"cannot create the session file {self.path}: {exc}") from exc
        comp = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}
        w = Writer(self._file, chunk_size=self.config.chunk_size, compression=comp[self.config.compression])
        try:  # the summary's chunk index, on disk till the end (else it grows in memory by ~0.3 MB a minute)
            self._chunk_indexes = spill_chunk_indexes(w, self.path.parent)
        except OSError as exc:
            self._file.close()
            self.path.unlink(missing_ok=True)  # (the empty file it had just created)
            raise RecordingError(f"cannot create the chunk index file beside {self.path}: {exc}") from exc
        w.start(profile=S.PROFILE, library=f"{_LIBRARY} {software_version()}")
        self._channels: dict[str, int] = {}
        for st in S.STREAMS.values():
            sid = w.register_schema(st.schema_name, "jsonschema", st.schema_bytes())
            self._channels[st.topic] = w.register_channel(st.topic, "json", sid, {"x-whirl-version": str(st.version)})
        self._camera_schema = w.register_schema(
            S.CAMERA_SCHEMA_NAME, "jsonschema", json.dumps(S.CAMERA_SCHEMA, sort_keys=True).encode()
        )
        w.add_metadata("whirl.session", self.metadata.record(self._clock_offset))
        w.flush()
        self._writer = w
        self._thread = threading.Thread(target=self._run, name="session-recorder", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Drain the queue, write the counters and the file's summary, close it. A writer that failed is raised
        here as a RecordingError, unless `failure()` has already told the loop (which stopped on it)."""
        if self._thread is None:
            return
        self._stop.set()
        self._wake.set()
        self._thread.join()
        self._thread = None
        if self._error is not None and not self._error_told:
            raise RecordingError(self._failure_text()) from self._error

    @property
    def chunk_indexes(self) -> SpilledChunkIndexes | None:
        """The file's chunk indexes so far, on disk (`len`: the chunks written); None before `start` or where this
        mcap keeps them in memory."""
        return self._chunk_indexes

    def failure(self) -> str | None:
        if self._error is None:
            return None
        self._error_told = True
        return self._failure_text()

    def _failure_text(self) -> str:
        e = self._error
        return (
            f"the session recorder stopped writing {self.path}: {type(e).__name__}: {e} (what it wrote before is "
            f"kept: `whirl sessions recover {self.path} --output FIXED.mcap`)"
        )

    def __enter__(self) -> SessionRecorder:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- loop side (cheap, never blocks) ------------------------------------------------------------
    def _put(self, topic: str, t: float, obj: Any) -> None:
        q = self._q
        n = len(q)
        if n >= self._cap:
            self.dropped[topic] = self.dropped.get(topic, 0) + 1
            return
        q.append((topic, t, obj))
        if n >= self.high_water:
            self.high_water = n + 1

    def end_tick(self) -> None:
        self._wake.set()

    def glove(self, sample: GloveSample) -> None:
        self._put(S.GLOVE.topic, sample.t, sample)

    def spacemouse(self, state: SpaceMouseState) -> None:
        self._put(S.SPACEMOUSE.topic, state.t, state)

    def pedal(self, state: PedalState) -> None:
        self._put(S.PEDAL.topic, state.t, state)

    def hand_command(self, t: float, q_leap: NDArray[np.float64]) -> None:
        self._put(S.HAND_COMMAND.topic, t, (t, q_leap))

    def hand_state(self, state: HandState) -> None:
        self._put(S.HAND_STATE.topic, state.t, state)

    def arm_command(self, t: float, T_base_ee: NDArray[np.float64]) -> None:
        self._put(S.ARM_COMMAND.topic, t, (t, T_base_ee))

    def arm_state(self, state: ArmState) -> None:
        self._put(S.ARM_STATE.topic, state.t, state)

    def transition(self, tr: Transition) -> None:
        self._put(S.TRANSITION.topic, tr.t, tr)
        if tr.policy_action is not None:
            self._put(S.POLICY_ACTION.topic, tr.t, (tr.t, tr.policy_action, tr.prior_action))
        if tr.mode is Mode.HUMAN:
            self._put(S.OPERATOR_ACTION.topic, tr.t, (tr.t, tr.action))

    def event(self, ev: MuxEvent) -> None:
        self._put(S.EVENT.topic, ev.t, ev)

    def episode_begin(self, t: float, episode: int, task: str) -> None:
        self._put(S.EPISODE.topic, t, {"t": t, "kind": "begin", "episode": episode, "task": task, "outcome": None})

    def episode_end(self, t: float, episode: int, outcome: Outcome, steps: int) -> None:
        msg = {"t": t, "kind": "end", "episode": episode, "outcome": outcome.value, "steps": steps}
        self._put(S.EPISODE.topic, t, msg)

    def camera(self, frame: CameraFrame) -> None:
        self._put(S.CAMERA_PREFIX + frame.name, frame.t, frame)

    # -- writer thread -----------------------------------------------------------------------------
    def _log_ns(self, t: float) -> int:
        return int((t + self._clock_offset) * 1e9)

    def _camera_channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._writer.register_channel(topic, "json", self._camera_schema, {"x-whirl-version": "1"})
            self._channels[topic] = cid
        return cid

    def _write(self, topic: str, t: float, obj: Any) -> None:
        if topic != S.RECORDER.topic:
            self._last_t = t
        ns = self._log_ns(t)
        if topic.startswith(S.CAMERA_PREFIX):
            import base64

            msg: Any = {
                "timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
                "frame_id": obj.name,
                "data": base64.b64encode(obj.data).decode(),
                "format": obj.format,
                "t": t,
                "seq": obj.seq,
            }
            cid = self._camera_channel(topic)
        else:
            msg = self._encoders[topic](obj)
            cid = self._channels[topic]
        seq = self.written.get(topic, 0)
        self._writer.add_message(cid, ns, orjson.dumps(msg, default=_default, option=_OPT), ns, seq)
        self.written[topic] = seq + 1

    def _stats_t(self) -> float:
        """The recorder's own messages are stamped on the loop's clock (simulated or not): its latest message's t
        (the periodic ones wait for the first; a file with no loop message at all is stamped on the wall clock)."""
        return time.monotonic() if self._last_t is None else self._last_t

    def _stats_message(self) -> dict[str, Any]:
        return {
            "t": self._stats_t(),
            "written": dict(self.written),
            "dropped": dict(self.dropped),
            "queue_high_water": self.high_water,
        }

    def _run(self) -> None:
        c, q, w = self.config, self._q, self._writer
        last_flush = last_sync = last_stats = time.monotonic()
        try:
            while True:
                stopping = self._stop.is_set()
                n = 0
                while q and n < 2000:
                    topic, t, obj = q.popleft()
                    self._write(topic, t, obj)
                    n += 1
                    if n % 32 == 0:
                        time.sleep(0)  # hand the interpreter lock to the loop thread if it is waiting
                now = time.monotonic()
                if now - last_stats >= c.stats_interval_s and self._last_t is not None:  # (stamped on the loop's t)
                    self._write(S.RECORDER.topic, self._stats_t(), self._stats_message())
                    last_stats = now
                if now - last_flush >= c.flush_interval_s:
                    w.flush()
                    last_flush = now
                    if now - last_sync >= c.fsync_interval_s:
                        os.fsync(self._file.fileno())
                        last_sync = now
                if stopping and not q:
                    break
                if not q:
                    self._wake.wait(0.02)  # woken when the loop goes to sleep (or every 20 ms)
                    self._wake.clear()
            self._write(S.RECORDER.topic, self._stats_t(), self._stats_message())
            w.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        except BaseException as exc:  # surfaced by stop(); the file stays recoverable
            self._error = exc
        finally:
            try:
                self._file.close()
            except OSError as exc:  # (a full disk: the buffered bytes cannot go out either)
                self._error = self._error or exc
            if self._chunk_indexes is not None:
                self._chunk_indexes.close()
