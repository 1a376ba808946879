"""A stand-in for the Manus bridge: a real ZeroMQ PUSH socket that publishes a `GloveTrajectory` at
its rate from a background thread, in the bridge's formats or in whirl's msgpack, with faults to
inject for tests. Formats: `teleop.glove.wire`.

`fmt`:
- "bridge": per frame a skeleton CSV message then an ergonomics CSV message, as the Linux bridge sends
  them on one socket (the other hand's 20 ergonomics are zeros, as an unconnected glove sends);
- "ergonomics_csv" / "skeleton_csv": only that message kind;
- "msgpack": one whirl msgpack v1 message per frame (`t` = the sender's `time.monotonic()`, `seq` =
  frames sent so far).

Synthetic skeleton (25 nodes, `wire` node order): joint positions and segment orientations come from
the same chain kinematics as `HumanHand.fingertips` (thumb metacarpal at the CMC, proximal at the MCP,
distal at the IP; finger proximal at the MCP, intermediate at the PIP, distal at the DIP); the
finger metacarpal nodes, which the model does not have, are put a quarter of the way from the wrist
to the MCP with the wrist's orientation. The tip nodes carry the trajectory's `tips` (which include
its independent tip noise), so the driver must recover exactly the sent tips. Positions are mapped
to the Manus hand-local frame with the inverse of the axis map and placed at `root_position` /
`root_quat` (x, y, z, w) in the Manus world frame.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from types import TracebackType
from typing import Literal, Self

import msgpack
import numpy as np
import zmq
from numpy.typing import NDArray

from retarget.errors import ConfigError
from retarget.glove import GloveTrajectory
from retarget.synthetic_glove import HumanHand, SyntheticGlove
from teleop.errors import DeviceConnectionError
from teleop.glove import wire

PublisherFormat = Literal["bridge", "ergonomics_csv", "skeleton_csv", "msgpack"]
PUBLISHER_FORMATS: tuple[str, ...] = ("bridge", "ergonomics_csv", "skeleton_csv", "msgpack")
Fault = Literal["malformed", "short", "nan", "wrong_hand", "bad_version"]
FAULTS: tuple[str, ...] = ("malformed", "short", "nan", "wrong_hand", "bad_version", "zero_tips")


def hand_frame_nodes(
    hand: HumanHand, ergonomics: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Node positions (25, 3) [m] and orientations (25, 3, 3) in the glove wrist frame (ours) from
    ergonomics (20,) [deg], by the `HumanHand` chain kinematics (its tips equal `hand.fingertips`)."""
    points, frames = hand.chains(ergonomics)  # (5, 4, 3), (5, 3, 3, 3)
    pos = np.zeros((wire.N_SKELETON_NODES, 3))
    rot = np.repeat(np.eye(3)[None], wire.N_SKELETON_NODES, axis=0)
    thumb = wire.SKELETON_CHAINS[0]  # CMC, MCP, IP, tip: the tip takes the distal segment's frame
    for node, p, R in zip(thumb, points[0], (*frames[0], frames[0, 2]), strict=True):
        pos[node], rot[node] = p, R
    for i in range(1, 5):
        b = points[i, 0]
        chain = wire.SKELETON_CHAINS[i]  # metacarpal (modelled), MCP, PIP, DIP, tip
        nodes_p = (0.25 * b, b, points[i, 1], points[i, 2], points[i, 3])
        nodes_R = (np.eye(3), frames[i, 0], frames[i, 1], frames[i, 2], frames[i, 2])
        for node, p, R in zip(chain, nodes_p, nodes_R, strict=True):
            pos[node], rot[node] = p, R
    return pos, rot


def synthesize_skeleton(
    hand: HumanHand,
    ergonomics: NDArray[np.float64],
    tips: NDArray[np.float64],
    axis_map: NDArray[np.float64],
    root_position: NDArray[np.float64],
    root_quat: NDArray[np.float64],
    tip_nodes: tuple[int, ...] = wire.SKELETON_TIP_NODES,
) -> NDArray[np.float64]:
    """Skeleton nodes (25, 7) [x, y, z [m], qx, qy, qz, qw] in the Manus world frame whose tip nodes map
    back (`wire.skeleton_to_tips`) exactly to `tips` (5, 3) [m, glove wrist frame]."""
    pos, rot = hand_frame_nodes(hand, ergonomics)
    pos[list(tip_nodes)] = tips
    M = axis_map
    R_root = wire.quat_to_matrix(root_quat)
    nodes = np.zeros((wire.N_SKELETON_NODES, wire.N_NODE_FIELDS))
    nodes[:, 0:3] = root_position + (pos @ M) @ R_root.T  # p_w = p0 + R0 M^T p
    for k in range(wire.N_SKELETON_NODES):
        nodes[k, 3:7] = wire.matrix_to_quat(R_root @ M.T @ rot[k] @ M)
    nodes[wire.SKELETON_ROOT_NODE, 0:3] = root_position
    nodes[wire.SKELETON_ROOT_NODE, 3:7] = np.asarray(root_quat, dtype=np.float64) / np.linalg.norm(root_quat)
    return nodes


class GlovePublisher:
    """Publishes a glove trajectory on a ZeroMQ PUSH socket (see the module docstring).

    `bind=True` (default, like the bridge) binds `address` (port 0 picks a free port: read `endpoint`);
    the driver then connects. Every send is non-blocking (`dontwait`, like the bridge): a message with
    no connected peer or a full queue is dropped and counted in `dropped_on_send`. Thread-safe: all
    sends, from the background thread or from `send_frame` / `inject`, are serialised by a lock.
    """

    def __init__(
        self,
        trajectory: GloveTrajectory | None = None,
        *,
        address: str = "tcp://127.0.0.1:0",
        bind: bool = True,
        fmt: PublisherFormat = "msgpack",
        hand: Literal["right", "left"] = "right",
        glove_id: str = "6bb82ce1",
        other_glove_id: str | None = None,
        rate_hz: float | None = None,
        loop: bool = True,
        decimals: int | None = 3,
        axis_map: tuple[str, str, str] | None = None,
        root_position: tuple[float, float, float] = (0.0, 0.0, 0.0),
        root_quat: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0),
        hand_model: HumanHand | None = None,
        sndhwm: int = 1000,
    ) -> None:
        if fmt not in PUBLISHER_FORMATS:
            raise ConfigError(f"fmt must be one of {PUBLISHER_FORMATS}, got {fmt!r}")
        if hand not in wire.HANDS:
            raise ConfigError(f"hand must be one of {wire.HANDS}, got {hand!r}")
        for gid in (glove_id, other_glove_id):
            try:
                if gid is not None:
                    int(gid, 16)
            except ValueError:
                raise ConfigError(f"glove ids must be hexadecimal, got {gid!r}") from None
        if decimals is not None and not 0 <= decimals <= 17:
            raise ConfigError(f"decimals must be None (exact) or in [0, 17], got {decimals}")
        self.trajectory = trajectory if trajectory is not None else SyntheticGlove(seed=0).demo()
        if rate_hz is None:
            dt = np.diff(self.trajectory.t)
            rate_hz = float(1.0 / np.median(dt)) if dt.size else 120.0
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ConfigError(f"rate_hz must be > 0, got {rate_hz}")
        self.address, self.bind, self.fmt, self.hand = address, bind, fmt, hand
        self.glove_id, self.other_glove_id = glove_id.lower(), other_glove_id
        self.rate_hz, self.loop, self.decimals, self.sndhwm = rate_hz, loop, decimals, sndhwm
        self.axis = wire.axis_map_matrix(axis_map or wire.DEFAULT_AXIS_MAP[hand])
        self.root_position = np.asarray(root_position, dtype=np.float64)
        self.root_quat = np.asarray(root_quat, dtype=np.float64)
        self.hand_model = hand_model or HumanHand()
        self.sent_frames = 0
        self.sent_messages = 0
        self.dropped_on_send = 0
        self._ctx: zmq.Context[zmq.Socket[bytes]] | None = None
        self._sock: zmq.Socket[bytes] | None = None
        self._lock = threading.Lock()
        self._faults: deque[str] = deque()
        self._stop = threading.Event()
        self._paused = False
        self._thread: threading.Thread | None = None
        self._next_index = 0

    # -------------------------------------------------------------------------------- lifecycle

    def open(self) -> Self:
        """Create and bind/connect the socket (no sending yet). Idempotent."""
        if self._sock is not None:
            return self
        ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
        sock = ctx.socket(zmq.PUSH)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.SNDHWM, self.sndhwm)
        try:
            if self.bind:
                sock.bind(self.address)
            else:
                sock.connect(self.address)
        except zmq.ZMQError as exc:
            sock.close(linger=0)
            ctx.term()
            raise DeviceConnectionError(f"glove publisher: cannot open PUSH socket on {self.address!r}: {exc}") from exc
        self._ctx, self._sock = ctx, sock
        return self

    @property
    def endpoint(self) -> str:
        """The bound endpoint with its real port (after binding port 0)."""
        self.open()
        assert self._sock is not None
        return str(self._sock.getsockopt_string(zmq.LAST_ENDPOINT))

    def wait_for_peer(self, timeout_s: float = 2.0) -> bool:
        """Block until a PULL peer is connected (PUSH is writable), at most `timeout_s`."""
        self.open()
        assert self._sock is not None
        with self._lock:
            return bool(self._sock.poll(int(timeout_s * 1000), zmq.POLLOUT))

    def start(self) -> Self:
        """Start publishing from the background thread at `rate_hz`."""
        self.open()
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="glove-publisher", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close the socket. Safe to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        with self._lock:
            if self._sock is not None:
                self._sock.close(linger=0)
            if self._ctx is not None:
                self._ctx.term()
            self._sock = self._ctx = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def pause(self) -> None:
        """Stop sending frames until `resume()`; no frame is sent after this returns."""
        with self._lock:
            self._paused = True

    def resume(self) -> None:
        with self._lock:
            self._paused = False

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    # ---------------------------------------------------------------------------------- payloads

    def skeleton_nodes(self, i: int) -> NDArray[np.float64]:
        """The synthetic skeleton (25, 7) of frame `i` in the Manus world frame."""
        tr = self.trajectory
        return synthesize_skeleton(
            self.hand_model, tr.ergonomics[i], tr.tips[i], self.axis, self.root_position, self.root_quat
        )

    def _ergonomics_csv(self, ergo: NDArray[np.float64]) -> bytes:
        zeros = np.zeros(wire.N_ERGONOMICS_PER_HAND)
        left, right = (zeros, ergo) if self.hand == "right" else (ergo, zeros)
        return wire.encode_ergonomics_csv(left, right, self.decimals)

    def _skeleton_csv(self, nodes: NDArray[np.float64], glove_id: str | None = None) -> bytes:
        gloves = [wire.SkeletonGlove(glove_id or self.glove_id, nodes)]
        if self.other_glove_id is not None:
            other = nodes.copy()
            other[:, 0] += 0.3  # another glove, elsewhere; placed first, as the SDK's order is not by side
            gloves.insert(0, wire.SkeletonGlove(self.other_glove_id, other))
        return wire.encode_skeleton_csv(gloves, self.decimals)

    def frame_payloads(self, i: int, seq: int | None = None) -> list[bytes]:
        """The message(s) that publish frame `i` of the trajectory."""
        tr = self.trajectory
        if self.fmt == "msgpack":
            return [wire.encode_msgpack(time.monotonic(), self.hand, tr.ergonomics[i], tr.tips[i], seq=seq)]
        out = []
        if self.fmt in ("bridge", "skeleton_csv"):
            out.append(self._skeleton_csv(self.skeleton_nodes(i)))
        if self.fmt in ("bridge", "ergonomics_csv"):
            out.append(self._ergonomics_csv(tr.ergonomics[i]))
        return out

    def fault_payload(self, fault: str) -> bytes:
        """A faulty message in this publisher's format. Expected drop reasons: malformed -> "malformed",
        short -> "wrong_count", nan -> "non_finite", wrong_hand -> "wrong_hand" (msgpack) or "wrong_glove"
        (skeleton), bad_version -> "unknown_version" (msgpack only), zero_tips -> "tips_degenerate" (a skeleton or
        msgpack frame whose fingertips are all at the wrist: not yet tracked)."""
        if fault not in FAULTS:
            raise ConfigError(f"fault must be one of {FAULTS}, got {fault!r}")
        tr = self.trajectory
        ergo, tips = tr.ergonomics[0].copy(), tr.tips[0].copy()
        if fault == "zero_tips":
            if self.fmt == "msgpack":
                return wire.encode_msgpack(0.0, self.hand, ergo, np.zeros_like(tips))
            if self.fmt == "ergonomics_csv":
                raise ConfigError("fault 'zero_tips' needs tips (fmt 'bridge', 'skeleton_csv' or 'msgpack')")
            nodes = self.skeleton_nodes(0)
            nodes[:, :3] = nodes[wire.SKELETON_ROOT_NODE, :3]  # every node at the root (wrist): all tips at 0
            return self._skeleton_csv(nodes)
        if self.fmt == "msgpack":
            if fault == "malformed":
                return wire.encode_msgpack(0.0, self.hand, ergo, tips)[:-7]  # truncated map
            if fault == "short":
                msg = msgpack.unpackb(wire.encode_msgpack(0.0, self.hand, ergo, tips))
                msg["ergo"] = msg["ergo"][:19]
                return bytes(msgpack.packb(msg))
            if fault == "nan":
                ergo[5] = math.nan
                return wire.encode_msgpack(0.0, self.hand, ergo, tips)
            if fault == "wrong_hand":
                return wire.encode_msgpack(0.0, "left" if self.hand == "right" else "right", ergo, tips)
            return bytes(msgpack.packb({"v": 2, "t": 0.0}))
        if fault == "bad_version":
            raise ConfigError("fault 'bad_version' exists only for fmt='msgpack'")
        if fault == "wrong_hand":
            if self.fmt == "ergonomics_csv":
                raise ConfigError("fault 'wrong_hand' needs a skeleton (fmt 'bridge', 'skeleton_csv' or 'msgpack')")
            return self._skeleton_csv(self.skeleton_nodes(0), glove_id="deadbeef")
        if self.fmt == "skeleton_csv":
            payload = self._skeleton_csv(self.skeleton_nodes(0))
        else:
            payload = self._ergonomics_csv(ergo)
        fields = payload.split(b",")
        if fault == "malformed":
            fields[7] = b"abc"
        elif fault == "short":
            fields = fields[:-1]
        else:
            fields[7] = b"nan"
        return b",".join(fields)

    # ----------------------------------------------------------------------------------- sending

    def _send(self, payload: bytes) -> bool:
        """Caller holds the lock."""
        if self._sock is None:
            return False
        try:
            self._sock.send(payload, zmq.NOBLOCK)
        except zmq.Again:
            self.dropped_on_send += 1
            return False
        self.sent_messages += 1
        return True

    def send_frame(self, i: int) -> bool:
        """Send frame `i` now (from any thread); True if every message was queued."""
        self.open()
        with self._lock:
            ok = all([self._send(p) for p in self.frame_payloads(i, seq=self.sent_frames)])
            self.sent_frames += 1
            return ok

    def inject(self, fault: str) -> None:
        """Send one faulty message: before the next frame when running, else immediately."""
        payload = self.fault_payload(fault)
        if self.running:
            self._faults.append(fault)
            return
        self.open()
        with self._lock:
            self._send(payload)

    def send_raw(self, payload: bytes) -> bool:
        self.open()
        with self._lock:
            return self._send(payload)

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        n = len(self.trajectory)
        deadline = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                while self._faults:
                    self._send(self.fault_payload(self._faults.popleft()))
                if not self._paused:
                    i = self._next_index
                    for p in self.frame_payloads(i, seq=self.sent_frames):
                        self._send(p)
                    self.sent_frames += 1
                    self._next_index = i + 1
                    if self._next_index >= n:
                        if not self.loop:
                            return
                        self._next_index = 0
            deadline += period
            delay = deadline - time.monotonic()
            if delay < -5 * period:  # fell far behind (debugger, loaded CI): do not burst to catch up
                deadline = time.monotonic()
            elif delay > 0:
                self._stop.wait(delay)
