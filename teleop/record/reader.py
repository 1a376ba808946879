"""Read sessions back: decoded streams, the episode structure, and aligned 20 Hz transitions for learning.

`load_transitions(paths)` returns, for every consecutive pair of step records (k, k+1) of an episode,
`(o_k, a_k, a_bc_k, r_{k+1}, d_{k+1}, i_k, i_{k+1}, m_k)` and o_{k+1}: `a_k` is what was executed (the
operator's command on intervention steps), `m_k` is 1 only where the next-step pedal label i_{k+1}
was logged from a live pedal. Truncated files are read up to their last complete chunk.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from numpy.typing import NDArray

from retarget.errors import InvalidInputError, WhirlError
from teleop.record import schema as S
from teleop.record.scan import Records, ScanReport, scan


class SchemaVersionError(WhirlError):
    """A stream was written with a newer schema than this reader knows."""


@dataclass
class Episode:
    index: int
    task: str = ""
    t_begin: float = float("nan")
    t_end: float = float("nan")
    outcome: str | None = None  # None: the file ends inside it
    steps: int = 0
    human_steps: int = 0
    takeovers: int = 0


@dataclass
class Session:
    path: Path
    metadata: dict[str, str]
    report: ScanReport
    messages: dict[str, list[dict[str, Any]]]
    log_times: dict[str, list[int]]
    episodes: list[Episode] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        ts = [m[0] for m in self.log_times.values() if m] + [m[-1] for m in self.log_times.values() if m]
        return (max(ts) - min(ts)) / 1e9 if ts else 0.0


def _check_versions(rec: Records, path: Path) -> None:
    for ch in rec.channels.values():
        sch = rec.schemas.get(ch.schema_id)
        if sch is None:
            continue
        try:
            version = int(json.loads(sch.data).get("x-whirl-version", 1))
        except (ValueError, TypeError, AttributeError):
            continue
        known = S.KNOWN_VERSIONS.get(sch.name)
        if known is not None and version > known:
            raise SchemaVersionError(
                f"{path}: stream {ch.topic} uses {sch.name} v{version}; this whirl reads up to v{known} "
                f"(upgrade whirl to read it)"
            )


_JSON_TYPES: dict[str, tuple[type, ...]] = {
    "integer": (int,),
    "number": (int, float, type(None)),  # (a NaN or inf is written as null)
    "string": (str,),
    "boolean": (bool,),
    "array": (list,),
    "object": (dict,),
}


_Check = tuple[str, tuple[type, ...], bool, int | None, tuple[Any, ...] | None]


def _required_types(stream: S.Stream) -> tuple[_Check, ...]:
    """(field, Python types, bool refused, array length or None, allowed values or None) of each required field of a
    whirl stream with a plain JSON type. Times are numbers, never null (a NaN time would order nothing)."""
    out = []
    for key in stream.required:
        prop = stream.properties.get(key, {})
        kind = prop.get("type")
        types = _JSON_TYPES.get(kind, (object,)) if isinstance(kind, str) else (object,)
        if key == "t":
            types = (int, float)
        length = prop.get("minItems") if prop.get("minItems") == prop.get("maxItems") else None
        enum = tuple(prop["enum"]) if "enum" in prop else None
        out.append((key, types, kind in ("integer", "number"), length, enum))
    return tuple(out)


_REQUIRED = {topic: _required_types(st) for topic, st in S.STREAMS.items()}


def _nonconforming(topic: str, msg: Any) -> str | None:
    """What makes a decoded message unlike its whirl stream's schema (required fields and their JSON types), or
    None; a file written by another program can hold anything on a whirl topic."""
    req = _REQUIRED.get(topic)
    if req is None:
        return None
    if not isinstance(msg, dict):
        return f"a JSON {type(msg).__name__}, not an object"
    for key, types, not_bool, length, enum in req:
        if key not in msg:
            return f"no {key!r}"
        v = msg[key]
        if not isinstance(v, types) or (not_bool and isinstance(v, bool)):
            return f"{key!r} is {type(v).__name__}"
        if length is not None and isinstance(v, list) and len(v) != length:
            return f"{key!r} has {len(v)} entries, not {length}"
        if enum is not None and v not in enum:
            return f"{key!r} is {v!r}, not one of {list(enum)}"
    return None


def decoded_messages(
    path: str | Path, report: ScanReport, records: Records, topics: Iterable[str] | None = None
) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """(topic, log time [ns], message) of each message in file order, decoded and checked against its schema (one
    that is not is left out, and so is one of a topic not in `topics`; None: every topic); problems go into `report`.
    Nothing is kept: a pass over a long session in fixed memory (`whirl sessions info`, `verify`)."""
    path = Path(path)
    want = None if topics is None else set(topics)
    checked = 0
    for m in scan(path, report, records):
        ch = records.channels.get(m.channel_id)
        if ch is None:
            report.problems.append(f"message on unknown channel {m.channel_id}")
            continue
        if len(records.channels) != checked:
            _check_versions(records, path)
            checked = len(records.channels)
        if want is not None and ch.topic not in want:
            continue
        try:
            msg = orjson.loads(m.data)
        except orjson.JSONDecodeError as exc:
            report.problems.append(f"undecodable message on {ch.topic}: {exc}")
            continue
        if (why := _nonconforming(ch.topic, msg)) is not None:
            report.problems.append(f"message on {ch.topic} left out: {why} (schema {S.STREAMS[ch.topic].schema_name})")
            continue
        yield ch.topic, m.log_time, msg


def session_record(records: Records) -> dict[str, str]:
    """The file's `whirl.session` metadata ({} where it has none)."""
    return next((dict(md.metadata) for md in records.metadata if md.name == "whirl.session"), {})


def read_session(path: str | Path, topics: Iterable[str] | None = None) -> Session:
    path = Path(path)
    report, rec = ScanReport(path), Records()
    messages: dict[str, list[dict[str, Any]]] = {}
    log_times: dict[str, list[int]] = {}
    for topic, log_time, msg in decoded_messages(path, report, rec, topics):
        messages.setdefault(topic, []).append(msg)
        log_times.setdefault(topic, []).append(log_time)
    s = Session(path, session_record(rec), report, messages, log_times)
    s.episodes = _episodes(s)
    return s


class EpisodeTally:
    """The episodes of a session from its episode, transition and event messages as they come (file order)."""

    TOPICS = (S.EPISODE.topic, S.TRANSITION.topic, S.EVENT.topic)

    def __init__(self) -> None:
        self._eps: dict[int, Episode] = {}
        self._takeover_times: list[float] = []

    def add(self, topic: str, m: dict[str, Any]) -> None:
        if topic == S.EPISODE.topic:
            e = self._eps.setdefault(m["episode"], Episode(m["episode"]))
            if m["kind"] == "begin":
                e.task, e.t_begin = m.get("task", ""), m["t"]
            else:
                e.t_end, e.outcome, e.steps = m["t"], m.get("outcome"), m.get("steps", 0)
        elif topic == S.TRANSITION.topic:
            e = self._eps.setdefault(m["episode"], Episode(m["episode"]))
            e.human_steps += m["label"]
            if e.outcome is None:  # (an episode whose end is recorded has its steps from there)
                e.steps = max(e.steps, m["step"] + 1)
        elif topic == S.EVENT.topic and m["kind"] == "takeover":
            self._takeover_times.append(m["t"])

    def episodes(self) -> list[Episode]:
        for e in self._eps.values():
            end = e.t_end if e.outcome is not None else float("inf")
            e.takeovers = sum(1 for t in self._takeover_times if e.t_begin <= t <= end)
        return [self._eps[k] for k in sorted(self._eps)]


def _episodes(s: Session) -> list[Episode]:
    tally = EpisodeTally()
    for topic in (S.EPISODE.topic, S.TRANSITION.topic, S.EVENT.topic):  # (ends first: their steps stand)
        for m in s.messages.get(topic, []):
            tally.add(topic, m)
    return tally.episodes()


@dataclass(frozen=True)
class TransitionBatch:
    obs: NDArray[np.float64]  # (N, D)
    action: NDArray[np.float64]  # (N, 22) executed (operator's command where label == 1)
    prior_action: NDArray[np.float64]  # (N, 22) a_bc; NaN where none was recorded
    reward: NDArray[np.float64]  # (N,) r_{k+1}
    done: NDArray[np.float64]  # (N,) d_{k+1}
    label: NDArray[np.float64]  # (N,) i_k
    next_label: NDArray[np.float64]  # (N,) i_{k+1}
    mask: NDArray[np.float64]  # (N,) m_k: the next-step label is supervision
    next_obs: NDArray[np.float64]  # (N, D)
    episode: NDArray[np.int64]  # (N,) index into `episodes`
    step: NDArray[np.int64]  # (N,)
    t: NDArray[np.float64]  # (N,) [s] loop time of o_k (aligns camera frames, `learning.images`)
    next_t: NDArray[np.float64]  # (N,) [s] loop time of o_{k+1}
    episodes: tuple[tuple[str, int], ...]  # (session path, episode index) per episode id
    non_finite: int = 0  # pairs left out: a NaN or inf in o_k, a_k, o_{k+1} or r_{k+1} (`load_transitions`)
    incomplete: tuple[str, ...] = ()  # session files read in part (truncated or damaged: `whirl sessions verify`)
    outcomes: tuple[str | None, ...] = ()  # per episode id: how it ended (None: no end recorded, a file cut short)

    def __len__(self) -> int:
        return len(self.reward)


def session_metadata(path: str | Path) -> dict[str, str]:
    """The `whirl.session` metadata record of a session file ({} when it has none). The recorder writes it before
    any message: the file is read up to the first one (the whole file was read: 3 s for a 10 min session, minutes
    for a day's, per file that `whirl train` or `whirl teleop --replay` asks)."""
    path = Path(path)
    report, rec = ScanReport(path), Records()
    messages = scan(path, report, rec)
    try:
        for _ in messages:
            if session_record(rec):
                break
    finally:
        messages.close()  # (the file and its map)
    return session_record(rec)


def session_files(paths: str | Path | Sequence[str | Path]) -> list[Path]:
    items = [paths] if isinstance(paths, str | Path) else list(paths)
    out: list[Path] = []
    for p in map(Path, items):
        out.extend(sorted(p.glob("*.mcap")) if p.is_dir() else [p])
    return out


def load_transitions(
    paths: str | Path | Sequence[str | Path], outcomes: Sequence[str] | None = None
) -> TransitionBatch:
    """Every transition pair of the sessions; `outcomes` (e.g. ``("success",)``) keeps only episodes that
    ended so (the demonstrations a person would keep). The pair into a simulator's physics fault (an episode
    ended as `fault`, `teleop.sim.fault`) is left out: its next observation is no state. So is a pair with a
    non-finite observation, action or reward (the loop records what its devices gave; a learner cannot use it):
    counted in `TransitionBatch.non_finite`, and the episode has a gap there. A missing or non-finite prior
    action is no defect: it is filled later (`learning.replay.prior_actions`). A truncated or damaged file gives
    what it holds (a recording cut short by a crash) and is named in `TransitionBatch.incomplete`."""
    rows: list[tuple[Any, ...]] = []
    non_finite = 0
    incomplete: list[str] = []
    episodes: list[tuple[str, int]] = []
    ended_as: list[str | None] = []
    nan22 = np.full(22, np.nan)
    dims: dict[int, str] = {}  # observation size -> the first file that has it (one batch needs one size)
    for path in session_files(paths):
        s = read_session(path, topics=[S.TRANSITION.topic, S.EPISODE.topic, S.EVENT.topic])
        if not s.report.ok:
            incomplete.append(str(path))
        by_ep: dict[int, list[dict[str, Any]]] = {}
        keep = None if outcomes is None else {e.index for e in s.episodes if e.outcome in outcomes}
        faulted = {e.index for e in s.episodes if e.outcome == "fault"}  # (teleop.sim.fault)
        ended = {e.index: e.outcome for e in s.episodes}
        for tr in s.messages.get(S.TRANSITION.topic, []):
            if keep is not None and tr["episode"] not in keep:
                continue
            by_ep.setdefault(tr["episode"], []).append(tr)
        for n in {len(tr["obs"]) for recs in by_ep.values() for tr in recs}:
            dims.setdefault(n, str(path))
        if len(dims) > 1:
            listed = ", ".join(f"{f} {n} entries" for n, f in dims.items())
            raise InvalidInputError(
                f"the sessions' observations differ in size ({listed}): one batch needs sessions of one task, "
                "all with or all without the task state (`whirl demos --no-task-state`)"
            )
        for ep, recs in sorted(by_ep.items()):
            recs.sort(key=lambda r: r["step"])
            eid = len(episodes)
            episodes.append((str(path), ep))
            ended_as.append(ended.get(ep))
            for a, b in itertools.pairwise(recs):
                if b["step"] != a["step"] + 1 or a["done"] or a["truncated"]:
                    continue  # a gap (dropped messages) or a step after the end
                if b["truncated"] and ep in faulted:
                    continue  # into the state where the physics diverged: nothing to learn from
                if not finite_values(a["obs"], a["action"], b["obs"], b["reward"]):
                    non_finite += 1  # (a sensor's bad sample, recorded as it came: nothing to learn from)
                    continue
                prior = a["prior_action"]
                rows.append((
                    a["obs"], a["action"], nan22 if prior is None else prior, b["reward"], float(b["done"]),
                    a["label"], b["label"], float(a["label_available"] and b["label_available"]), b["obs"],
                    eid, a["step"], a["t"], b["t"],
                ))  # fmt: skip
    if not rows:
        z = np.zeros((0,))
        return TransitionBatch(
            np.zeros((0, 0)), np.zeros((0, 22)), np.zeros((0, 22)), z, z, z, z, z, np.zeros((0, 0)),
            np.zeros(0, np.int64), np.zeros(0, np.int64), z, z, tuple(episodes), non_finite, tuple(incomplete),
            tuple(ended_as),
        )  # fmt: skip
    cols = list(zip(*rows, strict=True))
    return TransitionBatch(
        obs=np.asarray(cols[0], dtype=np.float64),
        action=np.asarray(cols[1], dtype=np.float64),
        prior_action=np.asarray(cols[2], dtype=np.float64),
        reward=np.asarray(cols[3], dtype=np.float64),
        done=np.asarray(cols[4], dtype=np.float64),
        label=np.asarray(cols[5], dtype=np.float64),
        next_label=np.asarray(cols[6], dtype=np.float64),
        mask=np.asarray(cols[7], dtype=np.float64),
        next_obs=np.asarray(cols[8], dtype=np.float64),
        episode=np.asarray(cols[9], dtype=np.int64),
        step=np.asarray(cols[10], dtype=np.int64),
        t=np.asarray(cols[11], dtype=np.float64),
        next_t=np.asarray(cols[12], dtype=np.float64),
        episodes=tuple(episodes),
        non_finite=non_finite,
        incomplete=tuple(incomplete),
        outcomes=tuple(ended_as),
    )


def finite_values(*values: Any) -> bool:
    """Every number of each value (a list from JSON, null read as NaN) is finite."""
    return all(bool(np.isfinite(np.asarray(v, dtype=np.float64)).all()) for v in values)
