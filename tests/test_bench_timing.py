"""Tests of bench/timing.py: the fastest-block timer, the matmul rate and the replayed matmuls'
time on fake clocks, and the random-action floor."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bench import timing


def test_random_action_floor_is_positive():
    assert timing.random_action_sps(200) > 0
    assert timing.random_action_sps(200, episode_length=5) > 0
    assert timing.random_action_sps(200, stock=True) > 0


def test_time_per_call_is_the_fastest_blocks_time(monkeypatch):
    """Five blocks of 0.4 s, the fake call moving the fake clock: by 1 s a call in the first
    block (one call), 0.125 s in the second (four calls in 0.5 s), 0.25 s in the third and
    fourth (two calls each) and 1 s in the last. The least time per call is the second
    block's 0.125 s, neither the first's, the last's nor a mean over the blocks."""
    now = [0.0]
    steps = iter([1.0] + [0.125] * 4 + [0.25] * 4 + [1.0])
    monkeypatch.setattr(timing.time, "perf_counter", lambda: now[0])

    def call():
        now[0] += next(steps)

    assert timing.time_per_call(call, seconds=2.0, blocks=5) == 0.125
    assert next(steps, None) is None  # every block ran the calls the docstring counts


def test_matmul_rate_is_the_flops_of_the_timed_calls(monkeypatch):
    """2 m k n FLOPs per call over the time per call. A fake clock that moves 0.5 s per read:
    each of the five 0.4 s blocks times one call at 0.5 s."""
    clock = iter(np.arange(0.0, 1000.0, 0.5))
    monkeypatch.setattr(timing.time, "perf_counter", lambda: next(clock))
    rate = timing.matmul_rate(8, 4, 2, seconds=2.0)
    assert rate == pytest.approx(2 * 8 * 4 * 2 / 0.5)


def test_matmul_time_is_each_calls_time_times_its_count(monkeypatch):
    """A fake clock that moves 0.5 s per read times every call at 0.5 s (as in the matmul-rate
    test); 3 + 1 calls replayed on tensors of their recorded shapes and strides (a transposed
    view, a broadcast bias) take 2 s."""
    replayed = []
    clock = iter(np.arange(0.0, 1000.0, 0.5))
    monkeypatch.setattr(timing.time, "perf_counter", lambda: next(clock))
    matmuls = [
        ["mm", [[[8, 4], [4, 1]], [[4, 2], [1, 4]]], 3],
        ["addmm", [[[2], [1]], [[8, 4], [4, 1]], [[4, 2], [1, 4]]], 1],
    ]
    real_addmm = torch.ops.aten.addmm.default

    def addmm(bias, a, b):
        replayed.append([(list(t.shape), list(t.stride())) for t in (bias, a, b)])
        return real_addmm(bias, a, b)

    monkeypatch.setattr(torch.ops.aten.addmm, "default", addmm)
    assert timing.matmul_time(matmuls, seconds=2.0) == pytest.approx(2.0)
    assert replayed[0] == [([2], [1]), ([8, 4], [4, 1]), ([4, 2], [1, 4])]
