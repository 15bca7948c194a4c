"""Offline dataset layer: D4RL/Minari readers, the D4RL writer, the task registry and sampling."""

from cocoa_jax.data.tasks import ENVS, EnvSpec, Task, get_env_spec, normalized_score, parse_task
