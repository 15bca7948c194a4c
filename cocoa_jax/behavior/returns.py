"""Returns of a numpy behaviour policy in gymnasium's C MuJoCo, the simulator the datasets are collected in.

Used to pick and card the shipped policies (:mod:`cocoa_jax.behavior.select`). The policies trained
in MJX are evaluated by :mod:`cocoa_jax.evaluation`; this evaluator runs a :class:`NumpyPolicy` with
the collection's own action rule (sampled tanh-Gaussian, clipped, stored as float32).
"""

from __future__ import annotations

import numpy as np

from cocoa_jax.behavior.policy_io import NumpyPolicy
from cocoa_jax.data.tasks import get_env_spec
from cocoa_jax.envs.cpu import make_cpu_env


def numpy_policy_episodes(
    env: str,
    policy: NumpyPolicy | None,
    episodes: int = 10,
    *,
    seed: int = 0,
    deterministic: bool = False,
    version: str = "v4",
    max_episode_steps: int = 1000,
) -> tuple[np.ndarray, np.ndarray]:
    """``(returns, lengths)`` of ``episodes`` episodes in C MuJoCo (sampled actions unless deterministic),
    all episodes stepped together; undiscounted returns, lengths in steps (the time limit included).
    ``policy=None``: uniform random actions (D4RL's REF_MIN recipe)."""
    spec = get_env_spec(env)
    sims = [make_cpu_env(env, version) for _ in range(episodes)]
    rngs = [np.random.default_rng(np.random.SeedSequence([seed, 99, e])) for e in range(episodes)]
    obs = np.stack([s.reset(seed=int(r.integers(2**31 - 1)))[0] for s, r in zip(sims, rngs)])
    returns = np.zeros(episodes)
    lengths = np.zeros(episodes, np.int64)
    alive = np.ones(episodes, bool)
    for _ in range(max_episode_steps):
        idx = np.flatnonzero(alive)
        if not len(idx):
            break
        if policy is None:
            act = np.stack([rngs[i].uniform(-1.0, 1.0, spec.act_dim) for i in idx])
        elif deterministic:
            act = policy.mode(obs[idx])
        else:
            act = policy.sample(obs[idx], np.stack([rngs[i].standard_normal(spec.act_dim) for i in idx]))[0]
        act = np.clip(act, -1.0, 1.0).astype(np.float32)
        for j, i in enumerate(idx):
            o2, r, term, _, _ = sims[i].step(act[j].astype(np.float64))
            returns[i] += r
            lengths[i] += 1
            obs[i] = o2
            if term:
                alive[i] = False
    for s in sims:
        s.close()
    return returns, lengths


def numpy_policy_returns(env: str, policy: NumpyPolicy | None, episodes: int = 10, **kwargs) -> np.ndarray:
    """The returns of :func:`numpy_policy_episodes`."""
    return numpy_policy_episodes(env, policy, episodes, **kwargs)[0]
