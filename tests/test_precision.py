"""The learner's precision: bf16 only where the CPU has it in hardware ("auto"), typed errors otherwise."""

from __future__ import annotations

import pytest
import torch

from learning import precision
from retarget.errors import ConfigError
from tools.experiment import LadderConfig


@pytest.mark.parametrize("hardware", [False, True])
def test_auto_follows_the_hardware_and_explicit_choices_win(monkeypatch, hardware) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: hardware)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    assert precision.native_bf16() is hardware
    assert precision.resolve_bf16("auto") is hardware
    assert precision.resolve_bf16("bf16") is True
    assert precision.resolve_bf16("fp32") is False
    # the ladder resolves "auto" (None) into its config, so config.json records the precision used
    assert LadderConfig().bf16 is hardware
    assert LadderConfig(bf16=not hardware).bf16 is (not hardware)


def test_amx_alone_counts_as_hardware_bf16(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)
    assert precision.native_bf16()


def test_an_unknown_precision_names_the_choices() -> None:
    with pytest.raises(ConfigError, match=r"precision must be one of \('auto', 'bf16', 'fp32'\), got 'fp16'"):
        precision.resolve_bf16("fp16")


def test_bench_measures_only_hardware_precisions_by_default(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from tools.train import bench_learner

    seen: list[object] = []
    monkeypatch.setattr("learning.bench.run_bench", lambda steps, precisions, cameras: seen.append(precisions) or {})
    bench_learner(1)
    bench_learner(1, "both")
    assert seen == [None, (True, False)]
    with pytest.raises(ConfigError, match="precision must be one of"):
        bench_learner(1, "int8")
    monkeypatch.undo()
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    from learning.bench import run_bench

    r = run_bench(steps=1, warmup=0, threads=(1,), methods=("residual_rl",))
    assert [run["bf16"] for run in r["runs"]] == [False] and r["native_bf16"] is False
    assert r["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
