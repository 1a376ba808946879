"""`whirl sessions info | verify | recover`: what a session file holds, whether it is whole, and a valid
file rebuilt from every complete message of a damaged one."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from retarget.atomic import check_output_file
from retarget.errors import WhirlError
from teleop.record import schema as S
from teleop.record.reader import EpisodeTally, decoded_messages, finite_values, session_record
from teleop.record.scan import Records, ScanReport, scan


@dataclass
class RecoverReport:
    output: Path
    messages: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    scan: ScanReport | None = None


def recover(path: str | Path, output: str | Path) -> RecoverReport:
    """Copy every readable schema, channel, metadata record and message of `path` into a new, complete
    file at `output` (which must not exist)."""
    path, output = Path(path), Path(output)
    if output.resolve() == path.resolve():
        raise WhirlError("recover writes a new file: give an --output other than the input")
    if output.exists() or output.is_symlink():
        raise WhirlError(f"{output} exists: recover writes a new file (give another --output, or delete it)")
    if not path.is_file():
        raise WhirlError(f"cannot open session file {path}: {'a directory' if path.is_dir() else 'no such file'}")
    rep = RecoverReport(output)
    scan_rep, rec = ScanReport(path), Records()
    check_output_file(output)
    partial = output.with_name(output.name + ".partial")  # (renamed to `output` once whole: never a half file)
    try:
        _copy_records(path, partial, rep, scan_rep, rec)
        if output.exists():
            raise WhirlError(f"{output} appeared while recovering into it: left as it is")
        partial.replace(output)
    finally:
        partial.unlink(missing_ok=True)
    rep.scan = scan_rep
    return rep


def _copy_records(path: Path, output: Path, rep: RecoverReport, scan_rep: ScanReport, rec: Records) -> None:
    with open(output, "wb") as f:
        w = Writer(f, compression=CompressionType.LZ4)
        w.start(profile=S.PROFILE, library="whirl sessions recover")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        written_meta = 0
        for m in scan(path, scan_rep, rec):
            while written_meta < len(rec.metadata):
                md = rec.metadata[written_meta]
                w.add_metadata(md.name, dict(md.metadata))
                written_meta += 1
            cid = channel_ids.get(m.channel_id)
            if cid is None:
                ch = rec.channels.get(m.channel_id)
                if ch is None:
                    continue
                sid = schema_ids.get(ch.schema_id)
                if sid is None:
                    sch = rec.schemas.get(ch.schema_id)
                    sid = 0 if sch is None else w.register_schema(sch.name, sch.encoding, sch.data)
                    schema_ids[ch.schema_id] = sid
                cid = w.register_channel(ch.topic, ch.message_encoding, sid, dict(ch.metadata))
                channel_ids[m.channel_id] = cid
            w.add_message(cid, m.log_time, m.data, m.publish_time, m.sequence)
            rep.messages += 1
            topic = rec.channels[m.channel_id].topic
            rep.per_topic[topic] = rep.per_topic.get(topic, 0) + 1
        for md in rec.metadata[written_meta:]:
            w.add_metadata(md.name, dict(md.metadata))
        w.add_metadata("whirl.recovered", {"source": str(path), "problems": "; ".join(scan_rep.problems)[:4000]})
        w.finish()


def info(path: str | Path) -> dict[str, Any]:
    """What a session file holds, in one pass that keeps no message (a long session's file is gigabytes)."""
    path = Path(path)
    report, rec = ScanReport(path), Records()
    spans: dict[str, list[int]] = {}  # per topic: messages, first and last log time [ns]
    tally = EpisodeTally()
    dropped: dict[str, int] = {}
    takeovers = non_finite = 0
    bad_readings = {"arm": 0, "hand": 0}  # (the loop's robot readings with a NaN or inf, each held on the last good)
    for topic, log_time, m in decoded_messages(path, report, rec):
        span = spans.get(topic)
        if span is None:
            spans[topic] = [1, log_time, log_time]
        else:
            span[0] += 1
            span[1], span[2] = min(span[1], log_time), max(span[2], log_time)
        if topic in EpisodeTally.TOPICS:
            tally.add(topic, m)
        if topic == S.RECORDER.topic:
            dropped = m["dropped"]
        elif topic == S.EVENT.topic:
            takeovers += m["kind"] == "takeover"
            if m["kind"] == "bad_reading":
                for part in bad_readings:
                    bad_readings[part] += f"{part}:" in (m.get("detail") or "")
        elif topic == S.TRANSITION.topic:  # (JSON null is NaN)
            non_finite += not finite_values(m["obs"], m["action"], m["reward"])
    streams = {}
    for topic, (n, first, last) in sorted(spans.items()):
        span_s = (last - first) / 1e9
        streams[topic] = {"messages": n, "rate_hz": (n - 1) / span_s if span_s > 0 else 0.0}
    meta = session_record(rec)
    times = [t for _, first, last in spans.values() for t in (first, last)]
    return {
        "path": str(path),
        "complete": report.complete,
        "problems": report.problems,
        "duration_s": (max(times) - min(times)) / 1e9 if times else 0.0,
        "metadata": {k: meta[k] for k in ("task", "robot", "software_version", "started_at") if k in meta},
        "streams": streams,
        "episodes": [
            {
                "index": e.index,
                "outcome": e.outcome,
                "steps": e.steps,
                "human_steps": e.human_steps,
                "takeovers": e.takeovers,
                "intervention_fraction": e.human_steps / e.steps if e.steps else 0.0,
            }
            for e in tally.episodes()
        ],
        "takeovers": takeovers,
        "dropped": dropped,
        "non_finite_transitions": non_finite,  # steps with a NaN or inf in o, a or r: no learner uses them
        "bad_robot_readings": bad_readings,
    }


def format_info(d: dict[str, Any]) -> str:
    lines = [
        f"{d['path']}: {'complete' if d['complete'] else 'NOT complete'}, {d['duration_s']:.1f} s, "
        f"{d['takeovers']} takeovers; " + ", ".join(f"{k} {v}" for k, v in d["metadata"].items()),
    ]
    for topic, st in d["streams"].items():
        lines.append(f"  {topic:<18} {st['messages']:>8} messages  {st['rate_hz']:7.1f} Hz")
    for e in d["episodes"]:
        lines.append(
            f"  episode {e['index']}: {e['outcome'] or 'unfinished'}, {e['steps']} steps, {e['takeovers']} takeovers, "
            f"intervention fraction {e['intervention_fraction']:.3f}"
        )
    if d["dropped"]:
        lines.append("  dropped by the recorder: " + ", ".join(f"{k} {v}" for k, v in d["dropped"].items()))
    if d["non_finite_transitions"]:
        lines.append(f"  {d['non_finite_transitions']} transitions with a NaN or inf (left out of training)")
    if any(d["bad_robot_readings"].values()):
        lines.append(
            "  robot readings with a NaN or inf (the last good one held): "
            + ", ".join(f"{k} {v}" for k, v in d["bad_robot_readings"].items())
        )
    for p in d["problems"]:
        lines.append(f"  problem: {p}")
    return "\n".join(lines)


def verify(path: str | Path) -> list[str]:
    """What is wrong with the file (empty list: nothing), in one pass that keeps no message."""
    path = Path(path)
    report, rec = ScanReport(path), Records()
    seen: set[str] = set()
    for topic, _, _ in decoded_messages(path, report, rec):
        seen.add(topic)
    problems = list(report.problems)
    meta = session_record(rec)
    if not meta:
        problems.append("no whirl.session metadata record")
    elif meta.get("format") != S.FORMAT:
        problems.append(f"metadata format is {meta.get('format')!r}, expected {S.FORMAT!r}")
    for topic in (S.TRANSITION.topic, S.EPISODE.topic):
        if topic not in seen:
            problems.append(f"no {topic} messages")
    return problems
