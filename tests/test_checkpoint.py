"""Crash safety of the learner's files: atomic saves, typed errors on truncated or foreign files, and a
training run that resumes cleanly after being killed mid-write."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from learning.agent import WhirlAgent
from learning.checkpoint import load_torch, save_torch, write_atomic, write_text_atomic
from learning.config import ActorCriticConfig, LearnerConfig, PriorConfig, WorldModelConfig, method_config
from learning.prior import BehaviourPrior, fit_prior
from learning.synergy import SynergyBasis, fit_synergies
from learning.synthetic import OBS_DIM, synthetic_batch
from retarget.errors import CheckpointError


class _Code:
    pass


def _config(method: str = "whirl") -> LearnerConfig:
    base = LearnerConfig(
        world_model=WorldModelConfig(latent_dim=16, hidden=32, ensemble=2),
        ac=ActorCriticConfig(encoder_hidden=32, critic_hidden=32, actor_hidden=16),
        prior=PriorConfig(chunk=2, hidden=32, depth=2, steps=5, batch_size=16),
        bf16=False,
    )
    return method_config(method, base)


@pytest.fixture(scope="module")
def data():
    return synthetic_batch(episodes=2, steps=12, seed=3)


def test_atomic_write_keeps_the_old_file_when_the_writer_fails(tmp_path: Path) -> None:
    path = tmp_path / "f.bin"
    write_text_atomic(path, "old")

    def crash(f):  # type: ignore[no-untyped-def]
        f.write(b"half of the new con")
        raise KeyboardInterrupt  # killed mid-write

    with pytest.raises(KeyboardInterrupt):
        write_atomic(path, crash)
    assert path.read_text() == "old"
    assert os.listdir(tmp_path) == ["f.bin"]  # no temporary left behind


def test_atomic_write_makes_one_temporary_file_with_the_umasks_mode(tmp_path: Path, monkeypatch) -> None:
    import tempfile

    from retarget.errors import OutputPathError

    made: list[str] = []
    mkstemp, temporary = tempfile.mkstemp, tempfile.TemporaryFile
    monkeypatch.setattr(tempfile, "mkstemp", lambda **kw: made.append("mkstemp") or mkstemp(**kw))
    monkeypatch.setattr(tempfile, "TemporaryFile", lambda **kw: made.append("probe") or temporary(**kw))
    old = os.umask(0o027)
    try:
        write_text_atomic(tmp_path / "sub" / "f.txt", "x")
    finally:
        os.umask(old)
    assert made == ["mkstemp"]  # (its own temporary is the probe of the folder: no second file)
    assert (tmp_path / "sub" / "f.txt").stat().st_mode & 0o777 == 0o640
    with pytest.raises(OutputPathError, match="/proc takes no new file"):
        write_text_atomic(Path("/proc/f.txt"), "x")


def test_torch_round_trip_and_typed_errors(tmp_path: Path) -> None:
    path = tmp_path / "x.pt"
    save_torch({"w": torch.arange(3.0), "n": 2}, path)
    blob = load_torch(path)
    assert torch.equal(blob["w"], torch.arange(3.0)) and blob["n"] == 2
    with pytest.raises(CheckpointError, match="no checkpoint file"):
        load_torch(tmp_path / "missing.pt")
    raw = path.read_bytes()
    for cut in (len(raw) // 2, 64, len(raw) - 1):  # (torch raises RuntimeError or OSError, by where the cut falls)
        path.write_bytes(raw[:cut])
        with pytest.raises(CheckpointError, match=r"x\.pt: unreadable checkpoint .*truncated"):
            load_torch(path)
    big = tmp_path / "big.pt"  # a file of real size cut short (torch 2.13: "[Errno 22] Invalid argument")
    save_torch({"w": torch.zeros(4096)}, big)
    big.write_bytes(big.read_bytes()[:5000])
    with pytest.raises(CheckpointError, match=r"big\.pt: unreadable checkpoint .*truncated"):
        load_torch(big)
    path.write_text("not a torch file")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_torch(path)

    torch.save({"obj": _Code()}, path)  # weights_only: a pickled object is refused, never run
    with pytest.raises(CheckpointError, match="unreadable"):
        load_torch(path)


def test_agent_checkpoint_truncated_or_foreign(data, tmp_path: Path) -> None:
    synergy = fit_synergies(data, 3)
    agent = WhirlAgent(_config(), OBS_DIM, synergy)
    path = tmp_path / "agent.pt"
    agent.save(path)
    other = WhirlAgent(_config(), OBS_DIM, synergy)
    other.load(path)
    for a, b in zip(agent.actor.parameters(), other.actor.parameters(), strict=True):
        assert torch.equal(a, b)
    raw = path.read_bytes()
    path.write_bytes(raw[:-100])
    with pytest.raises(CheckpointError, match="agent checkpoint") as info:
        other.load(path)
    hinted = info.value.with_hint("restore it")
    assert hinted.path == str(path) and str(hinted) == f"{info.value}; restore it"
    # a checkpoint of another agent's sizes: named, not a bare size-mismatch RuntimeError
    WhirlAgent(_config(), OBS_DIM + 1, synergy).save(path)
    with pytest.raises(CheckpointError, match=f"not a checkpoint of this agent .*obs_dim {OBS_DIM}"):
        other.load(path)
    # a file that fails halfway (its world model of another size) or holds a NaN leaves the agent as it was
    before = {k: v.clone() for k, v in other.encoder.state_dict().items()}
    state = agent.state_dict()
    bad = dict(state, encoder={k: v + 1.0 for k, v in state["encoder"].items()})  # (loaded first)
    bad["world_model"] = {k: v[..., :1] for k, v in state["world_model"].items()}
    save_torch(bad, path)
    with pytest.raises(CheckpointError, match="not a checkpoint of this agent"):
        other.load(path)
    assert all(torch.equal(before[k], v) for k, v in other.encoder.state_dict().items())
    save_torch(dict(state, log_alpha=torch.tensor(float("nan"))), path)
    with pytest.raises(CheckpointError, match="non-finite log_alpha"):
        other.load(path)
    save_torch(torch.zeros(3), path)
    with pytest.raises(CheckpointError, match="not the dict of an agent's state"):
        other.load(path)
    # another method's checkpoint (its sizes alike): refused, not carried on with an untrained world model
    rrl = WhirlAgent(method_config("residual_rl", _config()), OBS_DIM, synergy)
    rrl.save(path)
    with pytest.raises(CheckpointError, match="a checkpoint of method flags .*'use_world_model': False"):
        other.load(path)


def test_prior_and_synergy_truncated(data, tmp_path: Path) -> None:
    prior, _ = fit_prior(data, _config().prior, seed=0)
    p = tmp_path / "prior.pt"
    prior.save(p)
    assert BehaviourPrior.load(p).obs_dim == prior.obs_dim
    p.write_bytes(p.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="behaviour prior"):
        BehaviourPrior.load(p)
    save_torch({"config": {"chunk": 2}}, p)
    with pytest.raises(CheckpointError, match="not a behaviour prior"):
        BehaviourPrior.load(p)

    s = tmp_path / "W"  # saved to exactly this name (numpy would append .npz to a bare path)
    fit_synergies(data, 3).save(s)
    assert SynergyBasis.load(s).components.shape == (3, 16)
    s.write_bytes(s.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="not a synergy basis"):
        SynergyBasis.load(s)
    with pytest.raises(CheckpointError, match="no synergy basis"):
        SynergyBasis.load(tmp_path / "none.npz")
    np.savez(tmp_path / "bad.npz", components=np.zeros((3, 15)), mean=0, explained_variance=0, explained_ratio=0)
    with pytest.raises(CheckpointError, match=r"\(K, 16\)"):
        SynergyBasis.load(tmp_path / "bad.npz")
    good = fit_synergies(data, 3)
    arrays = {"components": good.components, "mean": good.mean, "explained_variance": good.explained_variance,
              "explained_ratio": good.explained_ratio}  # fmt: skip
    for change, words in (
        ({"mean": np.zeros(5)}, r"mean \(16,\)"),
        ({"explained_variance": np.zeros(7)}, "explained_variance"),
        ({"components": np.ones((3, 16))}, "not orthonormal"),
        ({"components": np.full((3, 16), np.nan)}, "NaN/inf"),
        ({"components": good.components + 0j}, "non-numbers"),
    ):
        np.savez(tmp_path / "bad.npz", **(arrays | change))
        with pytest.raises(CheckpointError, match=words):
            SynergyBasis.load(tmp_path / "bad.npz")
    np.save(tmp_path / "W.npy", good.components)
    with pytest.raises(CheckpointError, match="not a synergy basis"):
        SynergyBasis.load(tmp_path / "W.npy")
    save_torch(torch.zeros(3), p)  # (a bare tensor, not a prior's dict)
    with pytest.raises(CheckpointError, match="not a behaviour prior"):
        BehaviourPrior.load(p)
