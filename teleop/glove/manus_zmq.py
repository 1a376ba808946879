"""The Manus glove driver: a ZeroMQ PULL socket reading the Manus-to-LEAP bridge (ergonomics CSV +
skeleton CSV) or whirl's msgpack stream; formats and sources are in `teleop.glove.wire`.

Sockets. The bridge `bind`s its PUSH socket on `tcp://*:8000` (Windows client: skeleton on 8000,
ergonomics on 8001), so against the real bridge use `bind=False` (connect; the default) and list
8001 in `extra_addresses` for the Windows client: one PULL socket connects to several endpoints.
`bind=True` is for senders that connect to us (e.g. a `GlovePublisher(bind=False)`). The bridge's own
Python examples set `ZMQ_CONFLATE`; this driver must not: on the Linux bridge both message kinds share
one socket, and conflation would keep whichever came last and lose the other. A small `rcvhwm` bounds
the backlog instead, and `poll()` drains it.

Samples. A msgpack message is a complete sample. A bridge ergonomics message gives the ergonomics of
our hand (left or right half); its fingertips come from the newest skeleton of our glove if one was
received within `stale_after_s`, otherwise (`format="auto"` or `"ergonomics_csv"`) from the
`HumanHand` forward model of `retarget.synthetic_glove` -- an APPROXIMATION of an average adult hand,
not a measurement; such samples are counted in `stats.tips_from_model` and flagged by
`last_tips_from_model`. A skeleton message yields a sample when ergonomics were received within
`stale_after_s` (the two bridge streams are asynchronous, so such a sample may pair tips and angles
up to `stale_after_s` apart). With `format="skeleton_csv"` measured tips are required: ergonomics
without a fresh skeleton are dropped ("skeleton_stale"). Every sample's `t` is the driver's clock (`time.monotonic()`
by default) when `poll()` received it.

Drop reasons in `stats.dropped`: the `GloveWireError.reason` of the parse ("malformed", "wrong_count",
"non_finite", "unknown_version"), "unexpected_format" (a valid message of a kind `format` excludes),
"wrong_hand" (msgpack of the other hand), "wrong_glove" (skeleton of another `glove_id`),
"ambiguous_glove" (a two-glove skeleton with no `glove_id` to pick one), "out_of_range" (implausible
values), "tips_degenerate" (the five fingertips within `MIN_TIP_SPREAD_M` of one point, e.g. all zero: a skeleton
not yet tracked), "skeleton_stale", "glove_absent" (our half of an ergonomics message is exactly 20 zeros, the
bridge's value for a glove that is not connected; a real hand never reads exactly 0.000 everywhere),
"socket_error" (a ZeroMQ receive error; counted, not a message). Messages superseded by a newer one
in the same `poll()` are not dropped: they are received and replaced.
"""

from __future__ import annotations

import errno
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import zmq
from numpy.typing import NDArray

from retarget.errors import ConfigError
from retarget.glove import GloveSample
from retarget.synthetic_glove import HumanHand
from teleop.errors import DeviceConnectionError
from teleop.glove import wire
from teleop.interfaces import Glove, StreamStats

MIN_TIP_SPREAD_M = 0.005  # [m] the least extent of five real fingertips along some axis (a fist spans ~5 cm)

GloveFormat = Literal["auto", "ergonomics_csv", "skeleton_csv", "msgpack"]
FORMATS: tuple[str, ...] = ("auto", "ergonomics_csv", "skeleton_csv", "msgpack")
_ACCEPTS: dict[str, frozenset[str]] = {
    "auto": frozenset(["ergonomics_csv", "skeleton_csv", "msgpack"]),
    "ergonomics_csv": frozenset(["ergonomics_csv"]),
    "skeleton_csv": frozenset(["ergonomics_csv", "skeleton_csv"]),
    "msgpack": frozenset(["msgpack"]),
}


@dataclass(frozen=True)
class ManusZmqConfig:
    address: str = "tcp://127.0.0.1:8000"
    extra_addresses: tuple[str, ...] = ()  # more endpoints on the same socket (Windows bridge: ...:8001)
    bind: bool = False  # False: connect to a binding sender (the real bridge); True: bind, senders connect
    hand: Literal["right", "left"] = "right"
    format: GloveFormat = "auto"
    glove_id: str | None = None  # skeleton glove id (hex, as the bridge prints it); None: any single glove
    stale_after_s: float = 0.05  # [s] pairing window for ergonomics + skeleton, and `is_stale`
    rcvhwm: int = 16  # [messages] receive queue bound
    axis_map: tuple[str, str, str] | None = None  # Manus hand-local -> ours; None: wire.DEFAULT_AXIS_MAP[hand]
    tip_nodes: tuple[int, int, int, int, int] = wire.SKELETON_TIP_NODES
    root_node: int = wire.SKELETON_ROOT_NODE
    hand_scale: float = 1.0  # HumanHand.scaled factor of the tip model (ergonomics-only streams)
    max_abs_ergonomics_deg: float = 360.0
    max_abs_tip_m: float = 0.5  # [m] from the wrist
    max_messages_per_poll: int = 10_000

    def __post_init__(self) -> None:
        if not isinstance(self.extra_addresses, tuple):
            raise ConfigError(f"extra_addresses must be a tuple of endpoints, got {self.extra_addresses!r}")
        for value in self.endpoints:
            if not isinstance(value, str) or "://" not in value:
                raise ConfigError(f"addresses must be ZeroMQ endpoints like 'tcp://127.0.0.1:8000', got {value!r}")
            if value.startswith("tcp://"):  # (libzmq takes a port above 65535 modulo 65536, silently)
                port = value.rsplit(":", 1)[-1]
                lowest = 0 if self.bind else 1  # (binding port 0: any free one, `endpoint` tells which)
                if not (port.isdigit() and lowest <= int(port) <= 65535) and not (self.bind and port == "*"):
                    raise ConfigError(f"{value!r}: a TCP port is {lowest} to 65535, got {port!r}")
        if self.hand not in wire.HANDS:
            raise ConfigError(f"hand must be one of {wire.HANDS}, got {self.hand!r}")
        if self.format not in FORMATS:
            raise ConfigError(f"format must be one of {FORMATS}, got {self.format!r}")
        if self.glove_id is not None:
            try:
                int(self.glove_id, 16)
            except (TypeError, ValueError):
                raise ConfigError(f"glove_id must be a hexadecimal id like '6bb82ce1', got {self.glove_id!r}") from None
            object.__setattr__(self, "glove_id", self.glove_id.lower())
        if not (math.isfinite(self.stale_after_s) and self.stale_after_s > 0):
            raise ConfigError(f"stale_after_s must be > 0 [s], got {self.stale_after_s}")
        if not (isinstance(self.rcvhwm, int) and self.rcvhwm >= 1):
            raise ConfigError(f"rcvhwm must be an integer >= 1, got {self.rcvhwm!r}")
        if self.axis_map is not None:
            wire.axis_map_matrix(self.axis_map)
        nodes = (*self.tip_nodes, self.root_node)
        if len(self.tip_nodes) != 5 or not all(isinstance(i, int) and 0 <= i < wire.N_SKELETON_NODES for i in nodes):
            raise ConfigError(
                f"tip_nodes must be 5 and root_node 1 node index in [0, {wire.N_SKELETON_NODES}), "
                f"got {self.tip_nodes!r}, {self.root_node!r}"
            )
        if not 0.5 < self.hand_scale < 2.0:
            raise ConfigError(f"hand_scale must be in (0.5, 2.0), got {self.hand_scale}")
        if not (self.max_abs_ergonomics_deg > 0 and self.max_abs_tip_m > 0 and self.max_messages_per_poll >= 1):
            raise ConfigError("max_abs_ergonomics_deg, max_abs_tip_m must be > 0 and max_messages_per_poll >= 1")

    @property
    def endpoints(self) -> tuple[str, ...]:
        return (self.address, *self.extra_addresses)

    @property
    def axis_matrix(self) -> NDArray[np.float64]:
        return wire.axis_map_matrix(self.axis_map or wire.DEFAULT_AXIS_MAP[self.hand])


@dataclass
class GloveStreamStats(StreamStats):
    """`StreamStats` plus how the samples' fingertips were obtained."""

    samples: int = 0  # valid samples produced (some superseded within one poll)
    tips_from_skeleton: int = 0  # bridge samples whose tips are measured (skeleton)
    tips_from_model: int = 0  # bridge samples whose tips are the HumanHand approximation
    skeletons: int = 0  # valid skeletons of our glove received
    last_seq: int | None = None  # msgpack sender counter of the newest sample
    seq_gaps: int = 0  # msgpack frames missing by the sender counter


class ManusZmqGlove(Glove):
    """A Manus glove over ZeroMQ (see the module docstring)."""

    name = "manus-zmq glove"

    def __init__(self, config: ManusZmqConfig | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        self.config = config or ManusZmqConfig()
        self._clock = clock  # receive stamps and staleness (a SimulatedClock in faster-than-real-time runs)
        self._axis = self.config.axis_matrix
        self._model = HumanHand().scaled(self.config.hand_scale) if self.config.hand_scale != 1.0 else HumanHand()
        self._accepts = _ACCEPTS[self.config.format]
        self._ctx: zmq.Context[zmq.Socket[bytes]] | None = None
        self._sock: zmq.Socket[bytes] | None = None
        self._stats = GloveStreamStats()
        self._reset_stream_state()

    def _reset_stream_state(self) -> None:
        self._last_receive: float | None = None
        self._last_sender_t: float | None = None
        self._last_from_model = False
        self._skel_tips: NDArray[np.float64] | None = None
        self._skel_t = -math.inf
        self._ergo: NDArray[np.float64] | None = None
        self._ergo_t = -math.inf

    # -------------------------------------------------------------------------------- connection

    def _connect(self) -> None:
        cfg = self.config
        ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
        sock = ctx.socket(zmq.PULL)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVHWM, cfg.rcvhwm)
        try:
            for ep in cfg.endpoints:
                if cfg.bind:
                    sock.bind(ep)
                else:
                    sock.connect(ep)
        except zmq.ZMQError as exc:
            sock.close(linger=0)
            ctx.term()
            verb = "bind" if cfg.bind else "connect"
            if exc.errno == errno.EADDRINUSE:
                hint = "another process (or a second driver) is bound there: use another port, or bind=False"
            elif exc.errno == errno.EADDRNOTAVAIL:
                hint = "that address is not this machine's (bind on one of its own, e.g. 127.0.0.1)"
            else:
                hint = "check the endpoint, e.g. 'tcp://127.0.0.1:8000'"
            raise DeviceConnectionError(f"{self.name}: cannot {verb} PULL socket to {ep!r}: {exc}; {hint}") from exc
        self._ctx, self._sock = ctx, sock
        self._reset_stream_state()

    def _disconnect(self) -> None:
        if self._sock is not None:
            self._sock.close(linger=0)
        if self._ctx is not None:
            self._ctx.term()
        self._sock = self._ctx = None

    @property
    def endpoint(self) -> str:
        """The socket's last bound/connected endpoint (with the real port after binding port 0)."""
        self._require_connected()
        assert self._sock is not None
        return str(self._sock.getsockopt_string(zmq.LAST_ENDPOINT))

    # --------------------------------------------------------------------------------- streaming

    @property
    def stats(self) -> GloveStreamStats:
        return self._stats

    @property
    def last_receive_time(self) -> float | None:
        return self._last_receive

    @property
    def last_sender_time(self) -> float | None:
        """Sender timestamp [s] of the newest sample when its format carries one (msgpack), else None."""
        return self._last_sender_t

    @property
    def last_tips_from_model(self) -> bool:
        """True when the newest sample's fingertips are the HumanHand approximation, not measured."""
        return self._last_from_model

    def is_stale(self, now: float) -> bool:
        """No valid sample within `stale_after_s` before `now` (on the driver's clock)."""
        return self._last_receive is None or now - self._last_receive > self.config.stale_after_s

    def wait_readable(self, timeout_s: float) -> bool:
        """Block up to `timeout_s` until a message is waiting (for lock-step stand-ins; the loop never calls it)."""
        self._require_connected()
        assert self._sock is not None
        return bool(self._sock.poll(max(0, round(timeout_s * 1e3)), zmq.POLLIN))

    def poll(self) -> GloveSample | None:
        self._require_connected()
        sock = self._sock
        assert sock is not None
        newest: GloveSample | None = None
        for _ in range(self.config.max_messages_per_poll):
            try:
                payload = sock.recv(zmq.NOBLOCK, copy=True)
            except zmq.Again:
                break
            except zmq.ZMQError:
                self._stats.drop("socket_error")
                break
            now = self._clock()
            self._stats.received += 1
            sample = self._handle(payload, now)
            if sample is not None:
                newest = sample
                self._stats.samples += 1
                self._last_receive = now
        return newest

    def _handle(self, payload: bytes, now: float) -> GloveSample | None:
        try:
            fmt = wire.detect_format(payload)
            if fmt not in self._accepts:
                self._stats.drop("unexpected_format")
                return None
            frame = wire.parse(payload, fmt)
            if isinstance(frame, wire.MsgpackFrame):
                return self._on_msgpack(frame, now)
            if isinstance(frame, wire.ErgonomicsFrame):
                return self._on_ergonomics(frame.of(self.config.hand), now)
            return self._on_skeleton(frame, now)
        except wire.GloveWireError as exc:
            self._stats.drop(exc.reason)
            return None

    def _implausible(self, ergo: NDArray[np.float64] | None, tips: NDArray[np.float64] | None) -> str | None:
        """Why a frame's values cannot be a hand's (the drop reason), None if they can."""
        cfg = self.config
        for x, limit in ((ergo, cfg.max_abs_ergonomics_deg), (tips, cfg.max_abs_tip_m)):
            if x is None:
                continue
            top = float(np.max(np.abs(x)))
            if not math.isfinite(top):
                return "non_finite"
            if top > limit:
                return "out_of_range"
        if tips is not None and float(np.ptp(tips, axis=0).max()) < MIN_TIP_SPREAD_M:
            return "tips_degenerate"  # five fingertips at one point (e.g. all zero): a skeleton not yet tracked
        return None

    def _on_msgpack(self, frame: wire.MsgpackFrame, now: float) -> GloveSample | None:
        if frame.hand != self.config.hand:
            self._stats.drop("wrong_hand")
            return None
        if (why := self._implausible(frame.ergonomics, frame.tips)) is not None:
            self._stats.drop(why)
            return None
        if frame.seq is not None:
            last = self._stats.last_seq
            if last is not None and frame.seq > last + 1:
                self._stats.seq_gaps += frame.seq - last - 1
            self._stats.last_seq = frame.seq
        self._last_sender_t = frame.t
        self._last_from_model = False
        return GloveSample.trusted(now, frame.ergonomics, frame.tips)

    def _on_ergonomics(self, ergo: NDArray[np.float64], now: float) -> GloveSample | None:
        if not ergo.any():  # exactly 20 zeros: the bridge's ErgonomicsData_Init default, no glove on that side
            self._stats.drop("glove_absent")
            return None
        if (why := self._implausible(ergo, None)) is not None:
            self._stats.drop(why)
            return None
        self._ergo, self._ergo_t = ergo, now
        if self._skel_tips is not None and now - self._skel_t <= self.config.stale_after_s:
            self._stats.tips_from_skeleton += 1
            return self._emit(now, ergo, self._skel_tips, from_model=False)
        if self.config.format == "skeleton_csv":
            self._stats.drop("skeleton_stale")
            return None
        tips = self._model.fingertips(ergo)
        tips.flags.writeable = False
        self._stats.tips_from_model += 1
        return self._emit(now, ergo, tips, from_model=True)

    def _on_skeleton(self, gloves: tuple[wire.SkeletonGlove, ...], now: float) -> GloveSample | None:
        want = self.config.glove_id
        if want is not None:
            mine = [g for g in gloves if g.glove_id == want]
            if not mine:
                self._stats.drop("wrong_glove")
                return None
            glove = mine[0]
        elif len(gloves) == 1:
            glove = gloves[0]
        else:
            self._stats.drop("ambiguous_glove")
            return None
        tips = wire.skeleton_to_tips(glove.nodes, self._axis, self.config.tip_nodes, self.config.root_node)
        if (why := self._implausible(None, tips)) is not None:
            self._stats.drop(why)
            return None
        tips.flags.writeable = False
        self._skel_tips, self._skel_t = tips, now
        self._stats.skeletons += 1
        if self._ergo is not None and now - self._ergo_t <= self.config.stale_after_s:
            self._stats.tips_from_skeleton += 1
            return self._emit(now, self._ergo, tips, from_model=False)
        return None

    def _emit(self, now: float, ergo: NDArray[np.float64], tips: NDArray[np.float64], from_model: bool) -> GloveSample:
        self._last_sender_t = None
        self._last_from_model = from_model
        return GloveSample.trusted(now, ergo, tips)
