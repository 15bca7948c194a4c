"""A run's data: the task's file, read under the algorithm's convention, and its fingerprint."""

from __future__ import annotations

import dataclasses
import hashlib

import jax.numpy as jnp
import numpy as np

from cocoa_jax import algos
from cocoa_jax import data as data_lib
from cocoa_jax.train.config import TrainConfig


def load_raw(cfg: TrainConfig) -> tuple[data_lib.RawDataset, str]:
    """The task's per-step dataset and a line saying where it came from."""
    task = data_lib.parse_task(cfg.task)
    if cfg.dataset is not None:
        return data_lib.load_task(task, path=cfg.dataset), f"dataset file {cfg.dataset} (from --dataset)"
    from cocoa_jax.datagen.registry import get_dataset

    path, source = get_dataset(task, size=cfg.dataset_size)
    return data_lib.load_task(task, path=path), source


def prepare_transitions(cfg: TrainConfig, raw: data_lib.RawDataset) -> tuple[data_lib.Transitions, dict]:
    """The transitions the updates sample, as the algorithm's reference reads them, and their record."""
    defaults = algos.run_defaults(cfg.algo)
    t = data_lib.qlearning_dataset(raw, defaults.convention)
    info = {"convention": t.convention, "transitions": len(t)}
    # IQL's MuJoCo reward scaling: yihaosun1124/OfflineRL-Kit run_example/run_iql.py, normalize_rewards.
    if defaults.reward_scaling == "return_range":
        t, factor = data_lib.scale_rewards_by_return_range(t)
        info["reward_scale"] = factor
    if cfg.normalize_states:
        mean, std = state_moments(t.observations)
        t = dataclasses.replace(
            t,
            observations=normalize(t.observations, mean, std),
            next_observations=normalize(t.next_observations, mean, std),
        )
        info["state_mean"], info["state_std"] = mean.tolist(), std.tolist()
    # What the updates sample from; a resumed run checks it (the file at --dataset may have changed).
    info["sha256"] = fingerprint(
        {
            "observations": t.observations,
            "actions": t.actions,
            "rewards": t.rewards,
            "next_observations": t.next_observations,
            "terminals": t.terminals,
        }
    )
    return t, info


STATE_STD_EPS = 1e-3  # tinkoff-ai/CORL compute_mean_std(..., eps=1e-3)


def state_moments(observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean and std + ``STATE_STD_EPS`` of the dataset's observations (float32)."""
    obs = np.asarray(observations, np.float64)
    return obs.mean(0).astype(np.float32), (obs.std(0) + STATE_STD_EPS).astype(np.float32)


def normalize(x, mean, std):
    return (x - mean) / std


def normalized_act(algo: algos.Algorithm, mean, std) -> algos.Algorithm:
    """The algorithm acting on raw observations while its networks see standardised ones."""
    act, mean, std = algo.act, jnp.asarray(mean), jnp.asarray(std)

    def act_raw(pp, obs, key=None, deterministic=True):
        return act(pp, normalize(obs, mean, std), key, deterministic)

    return dataclasses.replace(algo, act=act_raw)


def fingerprint(arrays: dict[str, np.ndarray]) -> str:
    """sha256 of named arrays (keys sorted; dtype, shape and bytes): the training data, the COCOA models' data."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()
