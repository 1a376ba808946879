"""The session file's streams: one MCAP channel per stream, JSON messages (`json` encoding), each channel
with a versioned JSON Schema (`jsonschema` encoding) embedded in the file. Standard tools (the `mcap` CLI,
Foxglove) read every stream; camera frames use Foxglove's `foxglove.CompressedImage` schema.

Versioning: each schema carries `"x-whirl-version"`. A reader accepts versions up to the one it knows
(older files are upgraded field by field in `reader.py`), and refuses a newer one with an error that
says which stream and version. Add fields as optional; bump the version when a field changes meaning.

Times: every message has `t` [s], the loop's `time.monotonic()`; the MCAP log time is the same instant in
wall-clock nanoseconds (the session's metadata records the offset). Poses are
`{"position": [x, y, z] [m], "orientation": [qx, qy, qz, qw]}` in the arm base frame; joint vectors
follow `retarget.convention` (LEAP motor order, rad).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

FORMAT = "whirl.session"
FORMAT_VERSION = 1
PROFILE = ""  # no ROS profile


def _num() -> dict[str, Any]:
    return {"type": "number"}


def _vec(n: int | None = None, desc: str = "") -> dict[str, Any]:
    s: dict[str, Any] = {"type": "array", "items": {"type": "number"}}
    if n is not None:
        s["minItems"] = s["maxItems"] = n
    if desc:
        s["description"] = desc
    return s


def _nullable(s: dict[str, Any]) -> dict[str, Any]:
    return {"oneOf": [s, {"type": "null"}]}


_POSE = {
    "type": "object",
    "properties": {"position": _vec(3, "[m] base frame"), "orientation": _vec(4, "quaternion x, y, z, w")},
    "required": ["position", "orientation"],
}
_T = {"type": "number", "description": "[s] loop clock (time.monotonic)"}


@dataclass(frozen=True)
class Stream:
    topic: str
    schema_name: str
    version: int
    properties: dict[str, Any]
    required: tuple[str, ...]
    description: str

    def schema(self) -> dict[str, Any]:
        return {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": self.schema_name,
            "description": self.description,
            "x-whirl-version": self.version,
            "type": "object",
            "properties": self.properties,
            "required": list(self.required),
        }

    def schema_bytes(self) -> bytes:
        return json.dumps(self.schema(), indent=1, sort_keys=True).encode()


def _stream(topic: str, name: str, desc: str, props: dict[str, Any], required: tuple[str, ...] | None = None) -> Stream:
    props = {"t": _T, **props}
    return Stream(topic, name, 1, props, tuple(props) if required is None else ("t", *required), desc)


GLOVE = _stream(
    "/glove",
    "whirl.GloveSample",
    "Raw glove sample as received (120 Hz): Manus ergonomics and fingertips in the glove wrist frame.",
    {"ergonomics": _vec(20, "[deg] thumb, index, middle, ring, pinky x MCPSpread, MCPStretch, PIP, DIP"),
     "tips": _vec(15, "[m] 5 fingertips x (x, y, z), wrist frame: x distal, y radial, z dorsal")},
)  # fmt: skip
SPACEMOUSE = _stream(
    "/spacemouse",
    "whirl.SpaceMouseState",
    "SpaceMouse after deadzone, scale and axis mapping (20 Hz).",
    {"twist": _vec(6, "[m/s, rad/s] base frame"), "buttons": {"type": "array", "items": {"type": "boolean"}}},
)
PEDAL = _stream(
    "/pedal",
    "whirl.PedalState",
    "Debounced pedal (120 Hz); engaged = the operator drives.",
    {"pressed": {"type": "boolean"}, "engaged": {"type": "boolean"}, "presses": {"type": "integer"}},
)
HAND_COMMAND = _stream("/hand/command", "whirl.HandCommand", "LEAP hand goal (120 Hz).", {"q": _vec(16, "[rad]")})
HAND_STATE = _stream(
    "/hand/state",
    "whirl.HandState",
    "LEAP hand measured state (120 Hz).",
    {"q": _vec(16, "[rad]"), "dq": _vec(16, "[rad/s]"), "current_ma": _vec(16, "[mA]")},
)
ARM_COMMAND = _stream("/arm/command", "whirl.ArmCommand", "Flange target (20 Hz).", {"pose": _POSE})
ARM_STATE = _stream(
    "/arm/state",
    "whirl.ArmState",
    "Arm measured state (20 Hz).",
    {"q": _vec(7, "[rad]"), "dq": _vec(7, "[rad/s]"), "pose": _POSE},
)
POLICY_ACTION = _stream(
    "/policy/action",
    "whirl.PolicyAction",
    "What the policy asked for, before safety filters, and the behaviour-prior action it was built on.",
    {"action": _vec(22), "prior_action": _nullable(_vec(22))},
)
OPERATOR_ACTION = _stream(
    "/operator/action", "whirl.OperatorAction", "The operator's executed command while HUMAN.", {"action": _vec(22)}
)
TRANSITION = _stream(
    "/transition",
    "whirl.Transition",
    "One 20 Hz step (see teleop.episode): o_k, r_k and d_k of arriving at o_k, the executed a_k (the "
    "operator's command while HUMAN), a_bc_k, and the pedal label i_k.",
    {
        "episode": {"type": "integer"},
        "step": {"type": "integer"},
        "obs": _vec(None, "teleop.observation layout"),
        "action": _vec(22, "executed, teleop.action layout"),
        "prior_action": _nullable(_vec(22)),
        "policy_action": _nullable(_vec(22)),
        "reward": _num(),
        "done": {"type": "boolean"},
        "truncated": {"type": "boolean"},
        "label": {"type": "integer", "enum": [0, 1]},
        "label_available": {"type": "boolean"},
        "mode": {"type": "string", "enum": ["autonomous", "human", "estop"]},
        "clamped": {"type": "boolean"},
    },
)
EPISODE = _stream(
    "/episode",
    "whirl.Episode",
    "Episode boundaries: kind begin|end; outcome on end.",
    {
        "kind": {"type": "string", "enum": ["begin", "end"]},
        "episode": {"type": "integer"},
        "task": {"type": "string"},
        "outcome": _nullable({"type": "string", "enum": ["success", "failure", "timeout", "aborted", "fault"]}),
        "steps": {"type": "integer"},
    },
    required=("kind", "episode"),
)
EVENT = _stream(
    "/events",
    "whirl.Event",
    "Mux events: takeover, rebase, release, estop, glove_stale, glove_fresh, bad_policy_action ...; the loop's "
    "bad_reading (a robot reading with a NaN or inf; detail names the fields, e.g. 'arm: dq, T_base_ee').",
    {
        "kind": {"type": "string"},
        "q_hand": _nullable(_vec(16, "[rad] measured at the event")),
        "detail": {"type": "string"},
    },
    required=("kind",),
)
RECORDER = _stream(
    "/recorder/stats",
    "whirl.RecorderStats",
    "The recorder's own counters: messages written and dropped (queue overflow) per topic.",
    {"written": {"type": "object"}, "dropped": {"type": "object"}, "queue_high_water": {"type": "integer"}},
)

STREAMS: dict[str, Stream] = {
    s.topic: s
    for s in (
        GLOVE, SPACEMOUSE, PEDAL, HAND_COMMAND, HAND_STATE, ARM_COMMAND, ARM_STATE,
        POLICY_ACTION, OPERATOR_ACTION, TRANSITION, EPISODE, EVENT, RECORDER,
    )
}  # fmt: skip

#: Camera frames: Foxglove's CompressedImage, JSON-encoded (bytes as base64), topic /camera/<name>.
CAMERA_SCHEMA_NAME = "foxglove.CompressedImage"
CAMERA_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": CAMERA_SCHEMA_NAME,
    "x-whirl-version": 1,
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
        "t": _T,
        "seq": {"type": "integer", "description": "capture index: gaps are dropped frames"},
    },
    "required": ["timestamp", "frame_id", "data", "format"],
}
CAMERA_PREFIX = "/camera/"

#: Known schema versions by schema name (what this reader understands).
KNOWN_VERSIONS: dict[str, int] = {s.schema_name: s.version for s in STREAMS.values()} | {CAMERA_SCHEMA_NAME: 1}
