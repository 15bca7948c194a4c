"""Offline dataset layer: D4RL/Minari readers, the D4RL writer, the task registry and sampling.

Data flow: a file (D4RL HDF5 or Minari) -> :class:`RawDataset` (per-step arrays, host) ->
:func:`qlearning_dataset` under a named convention -> :class:`Transitions` (flat, host) ->
:func:`to_device` -> :class:`Batch` (device pytree) -> :func:`sample` / :func:`sample_per_seed`.
Online data (replay buffers, model rollouts) goes into a :class:`RingBuffer`; both sample with
:func:`uniform_rows`.
"""

from cocoa_jax.data.buffer import (
    Batch,
    LaneRows,
    row_indices,
    sample,
    sample_per_seed,
    take_rows,
    to_device,
    uniform_rows,
)
from cocoa_jax.data.d4rl import (
    RawDataset,
    default_dataset_dir,
    find_d4rl_file,
    load_d4rl_hdf5,
    load_task,
    write_d4rl_hdf5,
)
from cocoa_jax.data.errors import DatasetError
from cocoa_jax.data.minari import default_minari_dir, load_minari, write_minari
from cocoa_jax.data.qlearning import (
    CONVENTIONS,
    Transitions,
    qlearning_dataset,
    scale_rewards_by_return_range,
    split_trajectories,
    trajectory_ends,
    trajectory_returns,
)
from cocoa_jax.data.ring import RingBuffer, ring_init, ring_push, ring_sample
from cocoa_jax.data.tasks import ENVS, EnvSpec, Task, get_env_spec, normalized_score, parse_task

__all__ = [
    "Batch",
    "LaneRows",
    "CONVENTIONS",
    "DatasetError",
    "ENVS",
    "EnvSpec",
    "RawDataset",
    "RingBuffer",
    "Task",
    "Transitions",
    "default_dataset_dir",
    "default_minari_dir",
    "find_d4rl_file",
    "get_env_spec",
    "load_d4rl_hdf5",
    "load_minari",
    "load_task",
    "normalized_score",
    "parse_task",
    "qlearning_dataset",
    "row_indices",
    "ring_init",
    "ring_push",
    "ring_sample",
    "sample",
    "sample_per_seed",
    "scale_rewards_by_return_range",
    "split_trajectories",
    "take_rows",
    "to_device",
    "trajectory_ends",
    "trajectory_returns",
    "uniform_rows",
    "write_d4rl_hdf5",
    "write_minari",
]
