"""The machine's floors and timers of the speed measurement: the fastest-block timer, the
matmul rate on one thread, the time recorded matmuls take replayed alone, and the crossing env's
random-action rate."""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Optional

import numpy as np

TIMED_BLOCKS = 5  # time_per_call's blocks; the fastest one is the figure


def time_per_call(call: Callable[[], object], seconds: float, blocks: int = TIMED_BLOCKS) -> float:
    """The least seconds per call of `call` over `blocks` timed blocks of `seconds / blocks`
    each (at least one call a block). On a shared machine another process's burst slows some
    blocks; the fastest block is the time the call itself takes."""
    best = float("inf")
    for _ in range(blocks):
        calls, start = 0, time.perf_counter()
        while True:
            call()
            calls += 1
            if (elapsed := time.perf_counter() - start) >= seconds / blocks:
                break
        best = min(best, elapsed / calls)
    return best


def matmul_rate(m: int = 512, k: int = 256, n: int = 256, seconds: float = 2.0) -> float:
    """FLOP/s of an fp32 (m x k) @ (k x n) matmul on one torch thread (the SAC heads' shape),
    at the fastest of `time_per_call`'s blocks."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    a, b = torch.randn(m, k), torch.randn(k, n)
    for _ in range(20):
        a @ b
    per_call = time_per_call(lambda: a @ b, seconds)
    torch.set_num_threads(threads)
    return 2 * m * k * n / per_call


def random_action_sps(
    steps: int, seed: int = 0, episode_length: Optional[int] = None, stock: bool = False
) -> float:
    """Steps per second of uniform random actions in the crossing env as the scripts wrap it
    (episodes cut at `episode_length` steps if given; `stock`: MiniGrid's own env, its gen_obs,
    under the same wrappers)."""
    import gymnasium as gym

    import envs

    def make():
        env_id = envs.CROSSING_ID if stock else envs.FAST_CROSSING_ID
        env = envs.make_crossing(envs.TRAIN_LAYOUTS, env_id=env_id)
        env = env if episode_length is None else gym.wrappers.TimeLimit(env, episode_length)
        return gym.wrappers.RecordEpisodeStatistics(env)

    vector_env = gym.vector.SyncVectorEnv([make], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    vector_env.reset(seed=seed)
    actions = np.random.default_rng(seed).integers(0, vector_env.single_action_space.n, (steps, 1))
    start = time.perf_counter()
    for action in actions:
        vector_env.step(action)
    return steps / (time.perf_counter() - start)


def matmul_time(matmuls: list, seconds: float = 0.1) -> float:
    """Seconds that the recorded matmuls take, each [op, [[shape, stride], ...], count] replayed
    alone on one torch thread on random tensors of its shapes and strides, at the fastest of
    `time_per_call`'s blocks (cache-warm: at most the time the update spends in them)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    total = 0.0
    for op, tensors, count in matmuls:
        args = []
        for shape, stride in tensors:
            size = 1 + sum((n - 1) * step for n, step in zip(shape, stride))
            args.append(torch.randn(size).as_strided(shape, stride))
        call = getattr(torch.ops.aten, op).default
        call(*args)  # warm-up
        total += count * time_per_call(functools.partial(call, *args), seconds)
    torch.set_num_threads(threads)
    return total
