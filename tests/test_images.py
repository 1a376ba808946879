"""The image encoder option of the learner (`learning.images`): config, decoding, alignment, encoder, replay,
gradients, the live frame buffer, and (where headless GL exists) the whole path: record with the simulator's
cameras, `whirl train --cameras`, the trained run driving the loop and learning online."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from learning.agent import WhirlAgent
from learning.config import ImageConfig, LearnerConfig, method_config
from learning.images import (
    FrameBuffer,
    FrameDecoder,
    ImageEncoder,
    TransitionImages,
    frame_before,
    random_shift,
)
from learning.replay import Replay
from learning.synergy import fit_synergies
from learning.synthetic import OBS_DIM, synthetic_batch
from retarget.errors import ConfigError, InvalidInputError

simplejpeg = pytest.importorskip("simplejpeg")

CAMS = ImageConfig(cameras=("wrist", "front"))


def _jpeg(rgb: np.ndarray, quality: int = 95) -> bytes:
    return simplejpeg.encode_jpeg(np.ascontiguousarray(rgb), quality=quality, colorspace="RGB")


def _smooth_image(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A smooth colour image (JPEG keeps it within a few levels)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    a = rng.uniform(0.5, 2.0, (3, 2))
    chans = [127 + 100 * np.sin(2 * np.pi * (a[c, 0] * x + a[c, 1] * y)) for c in range(3)]
    return np.stack(chans, axis=-1).astype(np.uint8)


# --- config --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"cameras": ("wrist", "wrist")}, "cameras must be distinct"),
        ({"cameras": ("",)}, "cameras must be stream names"),
        ({"cameras": ("/camera/wrist",)}, "cameras must be stream names"),
        ({"height": 8}, r"height must be an int in \[16, 512\] px, got 8"),
        ({"width": 60.5}, r"width must be an int in \[16, 512\] px"),
        ({"channels": ()}, "channels must be 1 to 256 per layer, at least one layer"),
        ({"features": 0}, r"features must be in \[1, 1024\]"),
        ({"shift_px": 20}, r"shift_px must be in \[0, 16\] px, got 20"),
        ({"max_age_s": float("nan")}, r"max_age_s must be in \(0, 5\] s"),
    ],
)
def test_image_config_refuses_bad_values(kwargs, message) -> None:
    with pytest.raises(ConfigError, match=message):
        ImageConfig(**kwargs)


def test_image_config_defaults_and_json_round_trip() -> None:
    assert not ImageConfig().enabled and LearnerConfig().images == ImageConfig()  # the state vector by default
    assert CAMS.shape == (2, 3, 60, 80)
    import dataclasses

    back = ImageConfig(**json.loads(json.dumps(dataclasses.asdict(CAMS))))  # (lists back to tuples)
    assert back == CAMS
    with pytest.raises(ConfigError, match="needs at least one camera"):
        ImageEncoder(ImageConfig())


# --- decoding and alignment ----------------------------------------------------------------------------------
def test_decoder_halves_the_simulator_frames_and_scales_others() -> None:
    src = _smooth_image(120, 160)
    dec = FrameDecoder(60, 80)
    out = dec(_jpeg(src))
    assert out.shape == (3, 60, 80) and out.dtype == np.uint8
    ref = src.reshape(60, 2, 80, 2, 3).mean(axis=(1, 3)).transpose(2, 0, 1)  # the 2 x 2 box average
    assert np.abs(out.astype(float) - ref).mean() < 4.0
    big = dec(_jpeg(_smooth_image(480, 640, seed=1)))  # RealSense size: DCT-scaled 1/8 to exactly 80 x 60
    assert big.shape == (3, 60, 80)
    odd = FrameDecoder(60, 80)(_jpeg(_smooth_image(100, 100, seed=2)))  # no exact scale: nearest sampling
    assert odd.shape == (3, 60, 80)
    with pytest.raises(InvalidInputError, match="not a decodable JPEG"):
        dec(b"\xff\xd8 not a jpeg")


def test_frame_before_is_the_newest_frame_strictly_before() -> None:
    frame_t = np.array([0.0, 1 / 30, 2 / 30, 1.0])
    t = np.array([0.0, 1 / 30, 0.05, 0.5, 1.0 + 1e-6, 1.3])
    # t = 0: no frame before; 1/30: the frame at 0 (the one on the tick is not delivered yet); 0.5: 0.43 s old
    np.testing.assert_array_equal(frame_before(frame_t, t, 0.2), [-1, 0, 1, -1, 3, -1])
    rng = np.random.default_rng(0)
    ft = np.sort(rng.uniform(0, 10, 300))
    q = rng.uniform(0, 10, 500)
    j = frame_before(ft, q, 5.0)
    for qi, ji in zip(q, j, strict=True):  # brute force: the last frame time < q within 5 s
        before = np.flatnonzero((ft < qi) & (qi - ft <= 5.0))
        assert ji == (before[-1] if len(before) else -1)


def test_random_shift_is_a_replicate_padded_crop() -> None:
    g = torch.Generator().manual_seed(3)
    x = torch.randint(0, 256, (4, 2, 3, 12, 16), dtype=torch.uint8)
    out = random_shift(x, 3, torch.Generator().manual_seed(3))
    assert out.shape == x.shape and out.dtype == torch.uint8
    off = torch.randint(-3, 4, (2, 8, 1), generator=g)  # the same draw
    padded = F.pad(x.reshape(8, 3, 12, 16).float(), (3, 3, 3, 3), mode="replicate")
    for i in range(8):
        dy, dx = int(off[0, i]) + 3, int(off[1, i]) + 3
        np.testing.assert_array_equal(out.reshape(8, 3, 12, 16)[i].numpy(), padded[i, :, dy : dy + 12, dx : dx + 16])
    assert torch.equal(random_shift(x, 0), x)


def test_frame_buffer_picks_like_training_and_drops_a_bad_frame() -> None:
    cfg = ImageConfig(cameras=("wrist",), max_age_s=0.1)
    buf = FrameBuffer(cfg)
    assert buf.at(1.0) is None  # nothing yet
    a, b = _smooth_image(120, 160, 4), _smooth_image(120, 160, 5)
    buf.add("wrist", 1.00, _jpeg(a))
    buf.add("front", 1.01, _jpeg(b))  # a camera the encoder does not see: ignored
    assert buf.at(1.00) is None  # strictly before t
    img = buf.at(1.05)
    assert img is not None and img.shape == (1, 3, 60, 80)
    np.testing.assert_array_equal(img[0], FrameDecoder(60, 80)(_jpeg(a)))
    assert buf.at(1.2) is None  # 0.2 s old > max_age_s
    buf.add("wrist", 1.06, b"garbage")
    assert buf.at(1.07) is None and buf.bad_frames == 1  # dropped and counted once ...
    img2 = buf.at(1.07)  # ... then the frame before it serves
    assert img2 is not None and np.array_equal(img2, img)


# --- the encoder and the agent -------------------------------------------------------------------------------
def test_each_camera_has_its_own_features() -> None:
    torch.manual_seed(0)
    enc = ImageEncoder(CAMS)
    x = torch.randint(0, 256, (5, *CAMS.shape), dtype=torch.uint8)
    f = enc(x)
    assert f.shape == (5, 2 * CAMS.features) and f.abs().max() < 1
    y = x.clone()
    y[:, 1] = 255 - y[:, 1]  # change only the second camera's images
    g = enc(y)
    k = CAMS.features
    assert torch.equal(f[:, :k], g[:, :k]) and not torch.allclose(f[:, k:], g[:, k:])
    enc.bf16 = True  # bf16 autocast over the conv trunks: close to fp32
    assert (enc(x) - f).abs().max() < 0.1


def _image_replay(cfg: LearnerConfig, seed: int = 0) -> tuple[Replay, WhirlAgent]:
    data = synthetic_batch(episodes=6, steps=30, seed=seed)
    agent = WhirlAgent(cfg, OBS_DIM, fit_synergies(data, cfg.residual.synergies))
    replay = Replay(cfg.replay, OBS_DIM, cfg.method.use_interventions, cfg.images.shape)
    n = len(data)
    rows = np.arange(n)
    images = np.broadcast_to((rows % 251).astype(np.uint8)[:, None, None, None, None], (n, *cfg.images.shape))
    ok = rows % 10 != 0  # every tenth row has no frame
    replay.add_transitions(data, demo=data.episode < 2, images=TransitionImages(images.copy(), images.copy(), ok))
    assert replay.dropped_no_image == int((~ok).sum()) and sum(replay.sizes) == int(ok.sum())
    return replay, agent


def test_image_replay_keeps_images_with_their_rows_and_refuses_mismatches() -> None:
    cfg = method_config("whirl", LearnerConfig(images=CAMS))
    replay, _ = _image_replay(cfg)
    b = replay.sample(generator=torch.Generator().manual_seed(0))
    assert b.images is not None and b.next_images is not None and b.images.dtype == torch.uint8
    data = synthetic_batch(episodes=6, steps=30, seed=0)
    row = {tuple(np.round(o, 5)): i for i, o in enumerate(data.obs.astype(np.float32))}
    for o, img in zip(b.obs.numpy(), b.images, strict=True):
        i = row[tuple(np.round(o, 5))]
        assert i % 10 != 0 and int(img[0, 0, 0, 0]) == i % 251  # the row's own image; no dropped row
    state = Replay(cfg.replay, OBS_DIM)
    zeros = np.zeros((len(data), *CAMS.shape), np.uint8)
    imgs = TransitionImages(zeros, zeros, np.ones(len(data), bool))
    with pytest.raises(InvalidInputError, match="images are required by an image replay and refused by a state one"):
        state.add_transitions(data, images=imgs)
    with pytest.raises(InvalidInputError, match="images are required"):
        replay.add_transitions(data)
    small = ImageConfig(cameras=("wrist",))
    blank = np.zeros((len(data), *small.shape), np.uint8)
    wrong = TransitionImages(blank, blank, np.ones(len(data), bool))
    with pytest.raises(InvalidInputError, match=r"images of shape \(180, 1, 3, 60, 80\)"):
        replay.add_transitions(data, images=wrong)


def test_gradients_reach_the_image_trunks_from_the_critic_only() -> None:
    cfg = method_config("whirl", LearnerConfig(images=CAMS, seed=1))
    replay, agent = _image_replay(cfg)
    b = replay.sample(generator=torch.Generator().manual_seed(1))
    terms, _ = agent.loss_terms(b)
    trunk = list(agent.encoder.images.parameters())  # type: ignore[union-attr]

    def grads(loss: torch.Tensor) -> list[torch.Tensor | None]:
        return list(torch.autograd.grad(loss, trunk, retain_graph=True, allow_unused=True))

    assert all(g is not None and torch.isfinite(g).all() for g in grads(terms["critic"]))
    assert any(float(g.abs().sum()) > 0 for g in grads(terms["critic"]) if g is not None)
    for name in ("actor", "world_model", "temperature"):  # the actor and the world model read the detached latent
        assert all(g is None or float(g.abs().sum()) == 0.0 for g in grads(terms[name])), name
    target = [p.detach().clone() for p in agent.target_encoder.images.parameters()]  # type: ignore[union-attr]
    online = [p.detach().clone() for p in trunk]
    m = agent.update(b)
    assert np.isfinite(m["critic"]) and agent.skipped_updates == 0
    after = list(agent.target_encoder.images.parameters())  # type: ignore[union-attr]
    assert any(not torch.equal(a, t) for a, t in zip(after, target, strict=True))  # Polyak moved the target ...
    assert all(torch.equal(t, o) for t, o in zip(target, online, strict=True))  # ... from the same start
    with pytest.raises(InvalidInputError, match=r"the batch has none"):
        import dataclasses

        agent.loss_terms(dataclasses.replace(b, images=None))


def test_acting_with_images_and_the_checkpoint_round_trip(tmp_path) -> None:
    cfg = method_config("whirl", LearnerConfig(images=CAMS, seed=2))
    replay, agent = _image_replay(cfg, seed=2)
    for _ in range(3):
        agent.update(replay.sample(generator=torch.Generator().manual_seed(2)))
    obs, a_bc = np.zeros(OBS_DIM), np.zeros(22)
    img = np.full(CAMS.shape, 90, np.uint8)
    a1 = agent.residual_action(obs, a_bc, deterministic=True, images=img)
    a2 = agent.residual_action(obs, a_bc, deterministic=True, images=255 - img)
    assert a1.shape == (22,) and not np.allclose(a1, a2)  # the residual depends on the images
    with pytest.raises(InvalidInputError, match=r"this encoder sees the cameras \['wrist', 'front'\]"):
        agent.residual_action(obs, a_bc, deterministic=True)
    agent.save(tmp_path / "agent.pt")
    other = WhirlAgent(cfg, OBS_DIM, agent.actor.synergy.numpy())
    other.load(tmp_path / "agent.pt")
    np.testing.assert_array_equal(other.residual_action(obs, a_bc, deterministic=True, images=img), a1)
    state = WhirlAgent(method_config("whirl"), OBS_DIM, agent.actor.synergy.numpy())
    from retarget.errors import CheckpointError

    with pytest.raises(CheckpointError, match="not a checkpoint of this agent"):
        state.load(tmp_path / "agent.pt")  # a state-only agent cannot take an image agent's weights


def test_in_process_policy_and_learner_take_the_loops_frames() -> None:
    """`AgentPolicy` and `SyncLearner` (the ladder's): the policy acts on the newest frames captured before the
    step (without them, a state prior acts alone); the learner's rows hold the frames each of their steps saw."""
    from learning.online import AgentPolicy, SyncLearner
    from learning.prior import fit_prior
    from teleop.camera import CameraFrame
    from teleop.interfaces import HandState
    from teleop.mux import Mode, Transition

    cfg = method_config("residual_rl", LearnerConfig(images=CAMS, seed=1))
    data = synthetic_batch(episodes=4, steps=20, seed=1)
    prior, _ = fit_prior(data, dataclasses.replace(cfg.prior, steps=3), seed=1)
    agent = WhirlAgent(cfg, OBS_DIM, fit_synergies(data, cfg.residual.synergies), prior)
    with pytest.raises(ConfigError, match=r"encoder sees \['wrist', 'front'\], the replay holds none"):
        SyncLearner(agent, Replay(cfg.replay, OBS_DIM, True))
    replay = Replay(cfg.replay, OBS_DIM, True, CAMS.shape)
    learner = SyncLearner(agent, replay, min_rows=10**6)  # (rows only: no update)
    policy = AgentPolicy(agent, deterministic=True)
    assert policy.cameras == CAMS.cameras
    obs = data.obs[0]
    policy.hand_state(HandState(0.0, np.zeros(16), np.zeros(16), np.zeros(16)))
    no_frame = policy(obs)  # no frame yet: the state prior alone, counted
    assert no_frame is not None and policy.steps_without_image == 1
    np.testing.assert_array_equal(no_frame.action, no_frame.prior_action)
    level = {0.01: 40, 0.06: 200}  # each capture time's grey level
    for t, v in level.items():
        for name in CAMS.cameras:
            frame = CameraFrame(t, name, 160, 120, "jpeg", _jpeg(np.full((120, 160, 3), v, np.uint8)))
            policy.camera(frame)
            learner.camera(frame)
    policy.hand_state(HandState(0.05, np.zeros(16), np.zeros(16), np.zeros(16)))
    seen = policy(obs)
    assert seen is not None and policy.steps_without_image == 1 and not np.allclose(seen.action, seen.prior_action)
    a = np.zeros(22)
    for k, t in enumerate((0.05, 0.10)):
        learner.transition(Transition(t, data.obs[k], a, a, a, 0, Mode.AUTONOMOUS, False, episode=0, step=k))
    assert learner.rows == 1
    b = replay.sample(generator=torch.Generator().manual_seed(0))
    assert abs(int(b.images[0].float().mean()) - 40) <= 3 and abs(int(b.next_images[0].float().mean()) - 200) <= 3


def _goal_in_the_image(n_ep: int = 80, steps: int = 5, seed: int = 0):
    """A reach whose arm target is the goal itself, the goal shown only in a 16 x 16 image (a bright square
    where it lies) and the observations noise (as on a rig without an object pose, and with nothing else that
    tells the goal): only a prior that sees the image can know where to go."""
    b = synthetic_batch(episodes=n_ep, steps=steps, seed=seed)
    goal = b.obs[:, 36:39]
    action = b.action.copy()
    action[:, :3] = goal
    noise = 0.01 * np.random.default_rng(seed).normal(size=(len(b), 36))
    b = dataclasses.replace(b, obs=noise, next_obs=noise.copy(), action=action)
    cfg = ImageConfig(cameras=("front",), height=16, width=16, channels=(8, 8), features=16, shift_px=0)
    img = np.zeros((len(b), *cfg.shape), np.uint8)
    lo, hi = np.array([0.35, -0.05]), np.array([0.55, 0.15])  # (the synthetic goals' x, y range)
    ij = np.clip(((goal[:, :2] - lo) / (hi - lo) * 12).astype(int), 0, 12)
    for r, (i, j) in enumerate(ij):
        img[r, 0, :, i : i + 4, j : j + 4] = 255
    return b, cfg, TransitionImages(img, img.copy(), np.ones(len(b), bool))


def test_a_prior_that_sees_the_images_learns_what_only_they_show(tmp_path) -> None:
    from learning.config import PriorConfig
    from learning.prior import BehaviourPrior, fit_prior

    b, cfg, images = _goal_in_the_image()
    new, _, new_images = _goal_in_the_image(n_ep=10, seed=1)  # new goals
    base = PriorConfig(steps=400, relative=False, batch_size=128)
    state = fit_prior(b, base, seed=0)[0]
    seeing = fit_prior(b, dataclasses.replace(base, images=cfg), seed=0, images=images)[0]

    def error(prior, imgs) -> float:  # [m] mean |x, y target error| of the first chunk step on the new goals
        pairs = zip(new.obs, new_images.images, strict=True)
        pred = [prior.predict_chunk(o, None if imgs is None else im)[0, :2] for o, im in pairs]
        return float(np.abs(np.array(pred) - new.action[:, :2]).mean())

    e_state, e_seeing = error(state, None), error(seeing, new_images)
    assert e_seeing < 0.5 * e_state, (e_seeing, e_state)  # (measured: 2.8 vs 7.4 cm)
    obs = b.obs[0]
    a1 = seeing.predict_chunk(obs, images.images[0])
    seeing.save(tmp_path / "prior.pt")
    back = BehaviourPrior.load(tmp_path / "prior.pt")
    assert back.cameras == ("front",) and back.config.images == cfg
    np.testing.assert_array_equal(back.predict_chunk(obs, images.images[0]), a1)
    with pytest.raises(InvalidInputError, match=r"this prior sees the cameras \['front'\]: pass their images"):
        back.act(obs)
    with pytest.raises(InvalidInputError, match="images are required by a prior that sees cameras"):
        fit_prior(b, dataclasses.replace(base, images=cfg), seed=0)
    with pytest.raises(InvalidInputError, match="refused by a state one"):
        fit_prior(b, base, seed=0, images=images)
    # the agent acts with it: the prior's action depends on the image; with no frame the run holds (None)
    agent = WhirlAgent(method_config("bc"), 36, fit_synergies(b, 3), seeing)
    assert agent.cameras == ("front",)
    agent.reset()
    x1, _ = agent.act(obs, images=images.images[0])
    agent.reset()
    x2, _ = agent.act(obs, images=images.images[-1])
    assert not np.allclose(x1, x2)
    with pytest.raises(RuntimeError, match="needs a behaviour prior that sees no camera"):
        agent.act_prior(obs)
    with pytest.raises(ConfigError, match="the prior and the critic encoder must see the same cameras at one size"):
        WhirlAgent(method_config("whirl", LearnerConfig(images=CAMS)), 36, fit_synergies(b, 3), seeing)


def test_bench_with_cameras_reports_them() -> None:
    from learning.bench import run_bench
    from tools.train import compare_bench

    r = run_bench(steps=2, warmup=0, threads=(1,), precisions=(False,), methods=("whirl",), cameras=1)
    assert r["cameras"] == 1 and r["image_size"] == [60, 80] and r["best"]["whirl"]["updates_per_s"] > 0
    assert "not comparable (cameras 1 here, 0 in the baseline)" in compare_bench(r, {"runs": [], "cameras": 0})
    with pytest.raises(ConfigError, match="cameras must be 0 .* to 4, got 5"):
        run_bench(steps=1, cameras=5)


# --- the whole path with the simulator's cameras ---------------------------------------------------------------
@pytest.fixture(scope="module")
def camera_sessions(tmp_path_factory):
    from teleop.errors import DeviceConnectionError
    from teleop.sim.camera import SimCamera
    from teleop.sim.rig import SimRig

    try:
        SimCamera(SimRig()).connect().disconnect()
    except DeviceConnectionError as exc:
        pytest.skip(f"offscreen rendering unavailable: {exc}")
    from teleop.devices import DevicesConfig
    from tools.teleop_run import TeleopRunConfig, run_teleop

    d = tmp_path_factory.mktemp("camera_sessions")
    run_teleop(
        TeleopRunConfig(scripted=True, duration_s=6.0, record=str(d), devices=DevicesConfig(cameras=CAMS.cameras))
    )
    return d


def test_train_with_cameras_then_drive_and_learn(camera_sessions, tmp_path) -> None:
    from learning.online import RunPolicy, load_run
    from teleop.record import schema as S
    from teleop.record.reader import read_session
    from tools.teleop_run import TeleopRunConfig, run_teleop
    from tools.train import train

    run = tmp_path / "run"
    out = train([str(camera_sessions)], None, "whirl", 4, str(run), prior_steps=30, cameras=CAMS.cameras)
    # the recording's first steps have no frame (and, on a loaded machine, steps whose frames came late)
    assert out["cameras"] == ["wrist", "front"] and 0 < out["dropped_no_image"] < out["transitions"]
    agent, meta = load_run(run)
    assert agent.config.images == CAMS and meta["learner"]["images"]["cameras"] == ["wrist", "front"]
    assert RunPolicy(run).cameras == CAMS.cameras
    # the run opens the cameras it needs (none asked for here), acts on their frames and learns online from them
    rec = tmp_path / "rec"
    report = run_teleop(TeleopRunConfig(scripted=True, duration_s=4.0, policy=str(run), learn=True, record=str(rec)))
    # The first steps come before the renderer's first frames, and on a loaded machine frames come late (measured:
    # 3 of 80 steps idle, 21 and 45 with simulations running beside it): each such step is counted, and the run,
    # whose prior sees the cameras, gives no action there, which the mux holds and counts too.
    n_missing = report.counters["steps_without_image"]
    assert n_missing >= 1 and report.counters.get("policy_no_action", 0) == n_missing
    assert report.counters["learner_rows"] > 0, report.format()
    s = read_session(report.recording)
    assert {S.CAMERA_PREFIX + c for c in CAMS.cameras} <= set(s.messages)
    # evaluated in the simulator: the cameras render in lockstep, so only the first step has no frame (its own is
    # captured on the tick itself); the prior sees the cameras, so that step is held
    from tools.evaluate import evaluate_run

    ev = evaluate_run(run, episodes=1, seed=3, horizon=40)
    assert ev["cameras"] == ["wrist", "front"] and ev["task_state"] is True
    assert ev["steps_without_image"] == 1 and ev["policy_no_action"] == 1
    # a resumed run keeps its cameras; other cameras are refused
    with pytest.raises(ConfigError, match=r"was trained with cameras \['wrist', 'front'\]: resume it with those"):
        train([str(camera_sessions)], None, "whirl", 6, str(run), resume=True, cameras=("wrist",))
    train([str(camera_sessions)], None, "whirl", 6, str(run), resume=True)
    assert json.loads((run / "config.json").read_text())["learner"]["images"]["cameras"] == ["wrist", "front"]


def test_train_with_a_camera_the_sessions_lack(camera_sessions, tmp_path) -> None:
    from tools.train import train

    with pytest.raises(
        InvalidInputError, match=r"no frames of camera\(s\) \['top'\]; the session has \['front', 'wrist'\]"
    ):
        train([str(camera_sessions)], None, "whirl", 2, str(tmp_path / "r"), prior_steps=10, cameras=("wrist", "top"))


def test_demonstrations_on_a_simulated_clock_record_every_frame(camera_sessions, tmp_path) -> None:
    """`whirl demos --cameras`: the cameras render in lockstep with the simulated clock (`SimCameraConfig.lockstep`),
    so the recording holds a frame every 1/30 s of simulated time and every step but the first has its image."""
    from teleop.record import schema as S
    from teleop.record.reader import load_transitions, read_session
    from tools.sim_session import record_demos

    rep = record_demos("pick_cube", 1, tmp_path, seed=0, cameras=("wrist",))
    assert rep.successes == 1 and rep.recording is not None
    frames = read_session(rep.recording).messages[S.CAMERA_PREFIX + "wrist"]
    t = np.array([m["t"] for m in frames])
    np.testing.assert_allclose(np.diff(t), 1 / 30, atol=1e-6)
    assert len(t) == int(rep.sim_s * 30) + 1 and [m["seq"] for m in frames] == list(range(len(t)))
    from learning.images import transition_images

    batch = load_transitions(rep.recording)
    got = transition_images(batch, ImageConfig(cameras=("wrist",)))
    assert got.dropped == 1 and not got.ok[0]  # the first step: its frame is captured on the tick itself


def test_a_frame_that_does_not_decode_drops_its_steps(camera_sessions, monkeypatch) -> None:
    """A recorded frame that does not decode is no image: the steps it would serve are left out, not the run."""
    import learning.images as images_mod
    from teleop.record.reader import load_transitions

    batch = load_transitions(camera_sessions)
    cfg = ImageConfig(cameras=("wrist",))
    clean = images_mod.transition_images(batch, cfg)
    real = images_mod.FrameDecoder.__call__
    calls = {"n": 0}

    def flaky(self, data: bytes):  # every fifth frame decoded is damaged
        calls["n"] += 1
        if calls["n"] % 5 == 0:
            raise InvalidInputError("camera frame is not a decodable JPEG: damaged")
        return real(self, data)

    monkeypatch.setattr(images_mod.FrameDecoder, "__call__", flaky)
    damaged = images_mod.transition_images(batch, cfg)
    assert clean.ok.sum() >= 10 and damaged.dropped > clean.dropped
    assert not (damaged.ok & ~clean.ok).any()  # only steps of damaged frames are lost
    np.testing.assert_array_equal(damaged.images[damaged.ok], clean.images[damaged.ok])


def test_keypoints_are_where_the_feature_map_peaks() -> None:
    """pool "keypoints": per channel the softmax-weighted mean position of the last feature map, in [-1, 1]."""
    cfg = ImageConfig(cameras=("front",), height=16, width=24, channels=(1,), features=4, pool="keypoints")
    enc = ImageEncoder(cfg)
    assert enc.flat == 2 and enc.grid.shape == (8 * 12, 2)
    with torch.no_grad():  # one 3 x 3 tap on the red channel: the map is 25 at the bright pixel's cell, 0 elsewhere
        conv = enc.trunks[0][0]  # type: ignore[index]
        conv.weight.zero_()
        conv.bias.zero_()
        conv.weight[0, 0, 1, 1] = 50.0
    img = torch.zeros((1, *cfg.shape), dtype=torch.uint8)
    img[0, 0, 0, 10, 18] = 255  # row 10, column 18 -> the stride-2 cell (5, 9) of the 8 x 12 map
    kp = enc.pooled(img)[0, 0]
    np.testing.assert_allclose(kp.detach().numpy(), [-1 + 2 * 9 / 11, -1 + 2 * 5 / 7], atol=1e-6)  # (x, y)
    f = enc(img)
    assert f.shape == (1, 4) and f.abs().max() < 1
    f.sum().backward()
    assert enc.log_temperature.grad is not None  # the temperature is learned
    with pytest.raises(ConfigError, match=r"pool must be one of \('flatten', 'keypoints'\), got 'mean'"):
        ImageConfig(pool="mean")


def test_ladder_with_a_camera_and_without_the_task_state(camera_sessions, tmp_path) -> None:
    """`whirl experiment ladder --cameras wrist --no-task-state --prior-hide arm_dq`: the demonstrations record the
    camera, the prior sees it (and not the arm's velocities), the residual method's encoder and replay see it in
    training, the evaluation renders it; the report says so; the controls read the networks with the recorded
    frames; a resume with other observations is refused."""
    from learning.prior import BehaviourPrior
    from tools.demo_states import demo_states
    from tools.experiment import LadderConfig, _cell_agent, quick, run_ladder, trained_cell_agent
    from tools.intervention_head import intervention_head, steer_cell
    from tools.ladder_diagnose import _residual_units, diagnose
    from tools.placebo import placebo, placebo_agent

    cfg = quick(LadderConfig(task="pick_cube", cameras=("wrist",), task_state=False, prior_hide=("arm_dq",)))
    cfg = dataclasses.replace(cfg, demos=1, eval_episodes=1, methods=("residual_rl",), jobs=1, horizon=60)
    report = run_ladder(cfg, tmp_path)
    assert [r["method"] for r in report["success"]] == ["residual_rl"]
    prior = BehaviourPrior.load(tmp_path / "seed0" / "prior.pt")
    assert prior.cameras == ("wrist",) and prior.config.hide == ("arm_dq",) and prior.obs_dim == 36
    _, agent, demos = trained_cell_agent(tmp_path, 0, "residual_rl")
    assert agent.config.images.cameras == ("wrist",) and agent.obs_dim == 36 == demos.obs.shape[1]
    cell = json.loads((tmp_path / "cells" / "residual_rl_seed0.json").read_text())
    assert cell["learner"]["rows"] > 0 and cell["learner"]["updates"] > 0  # rows with their frames, learnt from
    md = (tmp_path / "report.md").read_text()
    assert "observations of the robot alone (no task state); the prior and the critic encoder also see the " in md
    assert "cameras wrist; the prior does not see arm_dq" in md
    # the controls read the networks with the cameras' recorded frames: diagnose and placebo on the demonstrations'
    # states, intervention-head on HIL rollouts of its own (recorded with the camera) and steering with the frames
    (row,) = diagnose(tmp_path)
    assert row["states"] + row["states_without_frames"] == len(demos) and row["states"] > 0.9 * len(demos)
    assert np.isfinite(row["grad_p50"]) and row["grad_p50"] > 0 and row["hand_cos_close"] is None  # (no task state)
    (draw,) = placebo(tmp_path, draws=1, jobs=1, arm=0.05, synergy=0.05)["draws"]
    assert draw["episodes"] == 1 and draw["residual_usage"]["steps"] > 0
    agent, _ = placebo_agent(str(tmp_path), 0, 0, 0.05, 0.05)
    ds = demo_states(demos, agent)
    use = np.abs(_residual_units(agent, ds, torch.as_tensor(ds.a_bc, dtype=torch.float32))).mean(0)
    assert use[:6].mean() == pytest.approx(0.05, rel=1e-3) and use[6:].mean() == pytest.approx(0.05, rel=1e-3)
    # intervention-head: an untrained whirl agent of this seed (training one here would double the test's time)
    whirl, _ = _cell_agent(cfg, 0, "whirl", str(tmp_path))
    whirl.save(tmp_path / "cells" / "whirl_seed0.pt")
    (head,) = intervention_head(tmp_path, episodes=1, horizon=5, jobs=1)["cells"]
    assert head["steps"] > 0 and np.isfinite(head["p_intv_elsewhere"]) and head["init"]["steps"] == head["steps"]
    (greedy,) = steer_cell(cfg, whirl, 0, "whirl", 1, ("head_greedy",), greedy_steps=1).values()  # (one of --steer's)
    assert greedy["steps"] > 0 and greedy["steps_without_image"] <= 1 and greedy["greedy_steps"] == 1
    with pytest.raises(ConfigError, match=r"cameras: \['wrist'\] -> \[\]"):
        run_ladder(dataclasses.replace(cfg, cameras=()), tmp_path)
    with pytest.raises(ConfigError, match="hide"):
        LadderConfig(prior_hide=("velocity",))
