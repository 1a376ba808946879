"""Camera images for the learner (the option beside the state vector, issue 6): config, decoding, alignment, encoder.

The default observation is the state vector (`teleop.observation`). With `ImageConfig.cameras` set, the critic
encoder E (Section 3.3: the latent z_t = E(s_t) that the critic, the actor and the world model all read) also sees
the recorded camera streams (`/camera/<name>`, JPEG, `teleop.camera`): z_t = E([o_t, phi(I_t)]), phi a small conv
trunk per camera trained by the critic's loss only (like the rest of E), with DrQ's random-shift augmentation.
The behaviour prior sees the same cameras through trunks of its own (`learning.prior`, `PriorConfig.images`).

Alignment: step k (its transition record's loop time t_k) sees, per camera, the newest frame captured strictly
before t_k. At run time the loop hands the policy the frames the cameras delivered before the control tick, and a
frame captured on the tick itself is still being rendered then; so training sees what acting saw. A step whose
newest frame is older than `max_age_s` (a stalled camera, the start of a recording), or whose frame does not
decode, has no image: its transitions are left out of training and counted, and at run time the policy gives no
action there (the loop holds the last safe target; `learning.online.RunPolicy`).

Sizes: images are stored as uint8 (C cameras, 3, H, W); 2 cameras at 60 x 80 are 28.8 kB a step, twice that per
replay row (o_t and o_{t+1}), so the paper's 15.5k replay rows take about 0.9 GB.
"""

from __future__ import annotations

import base64
import itertools
import math
import threading
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import Tensor, nn

from learning.config import ImageConfig
from retarget.errors import ConfigError, InvalidInputError
from teleop.record import schema as S
from teleop.record.reader import TransitionBatch, read_session


# --- decoding ---------------------------------------------------------------------------------------------------
class FrameDecoder:
    """JPEG bytes -> (3, H, W) uint8 RGB at the config's size: libjpeg-turbo's DCT scaling to the smallest of 1/1 ..
    1/8 that is at least H x W (cheap), then nearest-neighbour sampling to H x W (index maps cached per source
    size; an exact halving, as the simulator's 160 x 120 to 80 x 60, samples every pixel)."""

    def __init__(self, height: int, width: int) -> None:
        import simplejpeg  # (a core dependency; imported here so that importing this module stays light)

        self._decode = simplejpeg.decode_jpeg
        self.height, self.width = height, width
        self._maps: dict[tuple[int, int], tuple[NDArray[np.intp], NDArray[np.intp]]] = {}

    def __call__(self, data: bytes) -> NDArray[np.uint8]:
        try:
            img = self._decode(data, colorspace="RGB", min_height=self.height, min_width=self.width)
        except ValueError as exc:
            raise InvalidInputError(f"camera frame is not a decodable JPEG: {exc}") from exc
        h, w = img.shape[:2]
        if (h, w) != (self.height, self.width):
            maps = self._maps.get((h, w))
            if maps is None:
                rows = ((np.arange(self.height) + 0.5) * h / self.height).astype(np.intp)
                cols = ((np.arange(self.width) + 0.5) * w / self.width).astype(np.intp)
                maps = self._maps[(h, w)] = (rows[:, None], cols[None, :])
            img = img[maps[0], maps[1]]
        return np.ascontiguousarray(img.transpose(2, 0, 1))


# --- alignment with the transitions of a session -----------------------------------------------------------------
def frame_before(frame_t: NDArray[np.float64], t: NDArray[np.float64], max_age_s: float) -> NDArray[np.intp]:
    """Per query time t_k the index of the newest frame captured strictly before it (`frame_t` sorted
    ascending), -1 where there is none or it is older than `max_age_s`."""
    j = np.searchsorted(frame_t, t, side="left") - 1
    ok = (j >= 0) & (t - frame_t[np.maximum(j, 0)] <= max_age_s)
    return np.where(ok, j, -1).astype(np.intp)


def session_images(
    path: str | Path, times: NDArray[np.float64], config: ImageConfig
) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """(images (N, C, 3, H, W) uint8, ok (N,)) of one session at the loop times `times` (N,) [s]; a row without a
    frame of every camera (see the module docstring), or whose frame does not decode, is zeros with ok False. A
    session without one of the cameras' streams raises `InvalidInputError` naming the streams it has."""
    topics = [S.CAMERA_PREFIX + c for c in config.cameras]
    s = read_session(path, topics=topics)
    missing = [t for t in topics if not s.messages.get(t)]
    if missing:
        have = sorted(read_session(path, topics=None).messages)
        cams = [t.removeprefix(S.CAMERA_PREFIX) for t in have if t.startswith(S.CAMERA_PREFIX)]
        raise InvalidInputError(
            f"{path}: no frames of camera(s) {[t.removeprefix(S.CAMERA_PREFIX) for t in missing]}; "
            f"the session has {cams or 'no camera'} (record them: `whirl teleop --record DIR --cameras ...`, "
            "`whirl demos --cameras ...`)"
        )
    decode = FrameDecoder(config.height, config.width)
    times = np.asarray(times, dtype=np.float64)
    out = np.zeros((len(times), *config.shape), dtype=np.uint8)
    ok = np.ones(len(times), dtype=bool)
    for ci, topic in enumerate(topics):
        frames = sorted(s.messages[topic], key=lambda m: m["t"])
        j = frame_before(np.array([m["t"] for m in frames], dtype=np.float64), times, config.max_age_s)
        cache: dict[int, NDArray[np.uint8] | None] = {}
        for row in np.flatnonzero(j >= 0):
            k = int(j[row])
            if k not in cache:
                try:
                    cache[k] = decode(base64.b64decode(frames[k]["data"]))
                except (InvalidInputError, ValueError, TypeError, KeyError):  # (bad base64 or JPEG): no image
                    cache[k] = None
            img = cache[k]
            if img is None:
                j[row] = -1
            else:
                out[row, ci] = img
        ok &= j >= 0
    out[~ok] = 0
    return out, ok


@dataclass(frozen=True)
class TransitionImages:
    """The images of a `TransitionBatch`'s rows: at o_k and at o_{k+1}; `ok`: both exist (see `session_images`)."""

    images: NDArray[np.uint8]  # (N, C, 3, H, W)
    next_images: NDArray[np.uint8]  # (N, C, 3, H, W)
    ok: NDArray[np.bool_]  # (N,)

    @property
    def dropped(self) -> int:
        return int((~self.ok).sum())


def transition_images(batch: TransitionBatch, config: ImageConfig) -> TransitionImages:
    """The images of every row of `batch` (at its `t` and `next_t`, from the files its episodes came from)."""
    t, t_next, episode = batch.t, batch.next_t, batch.episode
    paths = [p for p, _ in batch.episodes]
    n = len(t)
    images = np.zeros((n, *config.shape), dtype=np.uint8)
    next_images = np.zeros_like(images)
    ok = np.zeros(n, dtype=bool)
    row_path = np.array(paths, dtype=object)[episode] if n else np.zeros(0, dtype=object)
    for path in dict.fromkeys(paths):
        rows = np.flatnonzero(row_path == path)
        if not len(rows):
            continue
        both, good = session_images(path, np.concatenate([t[rows], t_next[rows]]), config)
        images[rows], next_images[rows] = both[: len(rows)], both[len(rows) :]
        ok[rows] = good[: len(rows)] & good[len(rows) :]
    return TransitionImages(images, next_images, ok)


class FrameBuffer:
    """The live counterpart of `session_images`: the newest frames of each camera as a loop sink receives them
    (`add`, on the loop thread: an append), and the images a step at loop time t sees: per camera the newest
    frame captured strictly before t and at most `max_age_s` old (`pick`, no decoding), decoded by `images`
    (once per frame: a frame serves a step and that step again as the next one of its predecessor). A frame that
    does not decode is dropped and counted (`bad_frames`); the step then has no image."""

    def __init__(self, config: ImageConfig, keep: int = 8) -> None:
        self.config = config
        self._index = {c: i for i, c in enumerate(config.cameras)}
        self._frames: list[deque[tuple[float, bytes]]] = [deque(maxlen=keep) for _ in config.cameras]
        self._decoded: list[dict[float, NDArray[np.uint8]]] = [{} for _ in config.cameras]
        self._decode = FrameDecoder(config.height, config.width)
        self._lock = threading.Lock()  # (`add` on the loop thread; `pick` there or on a learner's)
        self.bad_frames = 0

    def add(self, name: str, t: float, data: bytes) -> None:
        i = self._index.get(name)
        if i is not None:
            with self._lock:
                self._frames[i].append((t, data))

    def pick(self, t: float) -> tuple[tuple[float, bytes], ...] | None:
        """Per camera (capture time, JPEG) of the frame step t sees; None where a camera has none."""
        out = []
        with self._lock:
            for frames in self._frames:
                f = next((f for f in reversed(frames) if f[0] < t), None)
                if f is None or t - f[0] > self.config.max_age_s:
                    return None
                out.append(f)
        return tuple(out)

    def images(self, picked: tuple[tuple[float, bytes], ...] | None) -> NDArray[np.uint8] | None:
        """`pick`'s frames decoded: (C, 3, H, W) uint8; None for None or a frame that does not decode."""
        if picked is None:
            return None
        out = np.empty(self.config.shape, dtype=np.uint8)
        for i, (ft, data) in enumerate(picked):
            cache = self._decoded[i]
            img = cache.get(ft)
            if img is None:
                try:
                    img = self._decode(data)
                except InvalidInputError:
                    self.bad_frames += 1
                    with self._lock:
                        frames = self._frames[i]
                        if (ft, data) in frames:
                            frames.remove((ft, data))
                    return None
                if len(cache) >= 4:
                    cache.pop(next(iter(cache)))
                cache[ft] = img
            out[i] = img
        return out

    def at(self, t: float) -> NDArray[np.uint8] | None:
        return self.images(self.pick(t))


# --- the encoder --------------------------------------------------------------------------------------------------
class ImageEncoder(nn.Module):
    """phi: uint8 images (B, C, 3, H, W) -> features (B, C * features) in (-1, 1); the last feature map read whole
    (`pool` "flatten") or as one keypoint per channel ("keypoints": spatial softmax).

    Each camera has its own conv trunk, its input in channels-last layout (and under bf16 autocast with `bf16`); the C
    linear maps are one batched matmul. (One grouped convolution for all cameras was measured 2-3x slower on
    CPU, fp32 and bf16, than a trunk per camera: at B 128, 2 cameras of 60 x 80, forward + backward 104 vs 47 ms.)"""

    def __init__(self, config: ImageConfig) -> None:
        super().__init__()
        if not config.enabled:
            raise ConfigError("ImageEncoder needs at least one camera (ImageConfig.cameras)")
        self.config = config
        n, h, w = len(config.cameras), config.height, config.width
        chans = (3, *config.channels)
        self.trunks = nn.ModuleList(
            nn.ModuleList(nn.Conv2d(a, b, 3, stride=2, padding=1) for a, b in itertools.pairwise(chans))
            for _ in range(n)
        )
        for _ in config.channels:
            h, w = (h + 1) // 2, (w + 1) // 2
        self.keypoints = config.pool == "keypoints"
        self.flat = 2 * chans[-1] if self.keypoints else chans[-1] * h * w
        if self.keypoints:  # the cells' positions in [-1, 1] (x across, y down) and a learned softmax temperature
            ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
            self.grid: Tensor
            self.register_buffer("grid", torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=1))  # (h w, 2)
            self.log_temperature = nn.Parameter(torch.zeros(n))
        bound = 1.0 / math.sqrt(self.flat)
        self.proj_w = nn.Parameter(torch.empty(n, self.flat, config.features).uniform_(-bound, bound))
        self.proj_b = nn.Parameter(torch.empty(n, 1, config.features).uniform_(-bound, bound))
        self.out_dim = n * config.features
        self.bf16 = False  # the conv trunks under bf16 autocast (set by the agent with `LearnerConfig.bf16`)

    def pooled(self, images: Tensor) -> Tensor:
        """(C, B, flat): what each camera's linear map reads (the last feature map, flattened or as keypoints)."""
        B = images.shape[0]
        flat = []
        for c, trunk in enumerate(self.trunks):
            x = images[:, c].float().div_(255.0).sub_(0.5).contiguous(memory_format=torch.channels_last)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
                for conv in trunk:  # type: ignore[attr-defined]
                    x = F.relu(conv(x), inplace=True)
            x = x.float()
            if self.keypoints:  # (B, K, h, w) -> per channel the expected position under softmax(x / T): (B, 2 K)
                attn = torch.softmax(x.flatten(2) / self.log_temperature[c].exp(), dim=-1)  # (B, K, h w)
                flat.append((attn @ self.grid).reshape(B, self.flat))
            else:
                flat.append(x.reshape(B, self.flat))
        return torch.stack(flat)

    def forward(self, images: Tensor) -> Tensor:
        B = images.shape[0]
        f = torch.baddbmm(self.proj_b, self.pooled(images), self.proj_w)  # (C, B, features)
        f = torch.tanh(F.layer_norm(f, (self.config.features,)))
        return f.transpose(0, 1).reshape(B, self.out_dim)


def random_shift(images: Tensor, pad: int, generator: torch.Generator | None = None) -> Tensor:
    """DrQ's augmentation: each image (B, C, 3, H, W) translated by an integer (dy, dx) in [-pad, pad]^2, the
    border replicated (the same as padding by `pad` with edge pixels and cropping H x W at a random corner).
    One gather over the flattened pixels (per image a (H W,) source index), not a loop over images."""
    if pad <= 0:
        return images
    B, C, _, H, W = images.shape
    n = B * C
    off = torch.randint(-pad, pad + 1, (2, n, 1), generator=generator)
    rows = (torch.arange(H).view(1, H) + off[0]).clamp_(0, H - 1)  # (n, H) source row of each output row
    cols = (torch.arange(W).view(1, W) + off[1]).clamp_(0, W - 1)  # (n, W)
    src = (rows.unsqueeze(2) * W + cols.unsqueeze(1)).view(n, 1, H * W).expand(n, 3, H * W)
    return torch.gather(images.reshape(n, 3, H * W), 2, src).view(B, C, 3, H, W)


__all__ = [
    "FrameBuffer",
    "FrameDecoder",
    "ImageConfig",
    "ImageEncoder",
    "TransitionImages",
    "frame_before",
    "random_shift",
    "session_images",
    "transition_images",
]
