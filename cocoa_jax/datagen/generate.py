"""Generate one D4RL-style dataset from the shipped behaviour policies.

Follows D4RL's recipe (Fu et al., D4RL: Datasets for Deep Data-Driven Reinforcement Learning, 2020;
``Farama-Foundation/D4RL`` ``scripts/generation/mujoco/{collect_data,convert_buffer,stitch_dataset}.py``).

Kinds: ``random`` (uniform actions), ``medium`` and ``expert`` (sampled actions of the shipped
policy), ``medium-replay`` (regenerated from the shipped replay sequence in the proportions the SAC
replay buffer held them, see DATASETS.md), ``medium-expert`` (D4RL's stitching of medium and expert).
All are collected in gymnasium's C MuJoCo and written through ``cocoa_jax.data.write_d4rl_hdf5``.
"""

from __future__ import annotations

import hashlib
import json
import pathlib
from collections.abc import Callable
from typing import Any

import numpy as np

from cocoa_jax.behavior import policy_io
from cocoa_jax.behavior.policy_io import GENERATOR_VERSION, PolicyNotShippedError
from cocoa_jax.data import write_d4rl_hdf5
from cocoa_jax.data.errors import DatasetError
from cocoa_jax.data.tasks import Task, normalized_score, parse_task
from cocoa_jax.datagen.collect import CollectConfig, collect, stitch, to_d4rl_layout

DATASET_KINDS = ("random", "medium", "medium-replay", "expert", "medium-expert")
DEFAULT_SIZE = 1_000_000
# One random stream per kind, so e.g. medium and expert never share action noise.
_STREAM = {"random": 1, "medium": 2, "expert": 3, "medium-replay": 4}
REPLAY_MANIFEST = "replay.json"


def generated_filename(task: Task, size: int | None, seed: int, generator_version: str = GENERATOR_VERSION) -> str:
    """D4RL's basename for the default recipe; size/seed (and earlier generator version) suffixes
    otherwise (never D4RL's name then)."""
    older = "" if generator_version == GENERATOR_VERSION else f"-gen{generator_version.rsplit('-', 1)[-1]}"
    if (size is None or size == DEFAULT_SIZE) and seed == 0 and not older:
        return task.d4rl_filename
    stem = task.d4rl_filename[: -len(".hdf5")]
    return f"{stem}-n{size if size is not None else 'default'}-s{seed}{older}.hdf5"


def load_replay_manifest(env: str, policy_dir=None) -> dict:
    """The shipped medium-replay recipe: ``segments`` = [{"policy": "random" | "replay_03", "steps": n}]."""
    root = pathlib.Path(policy_dir) if policy_dir is not None else policy_io.POLICY_DIR
    path = policy_io.resolve_policy_file(root, f"{env}/{REPLAY_MANIFEST}")
    if not path.is_file():
        raise PolicyNotShippedError(
            f"no medium-replay recipe for env {env!r}: expected {path} (written with the replay sequence by "
            f"{policy_io.train_command(env)})"
        )
    manifest = json.loads(path.read_text())
    if "segments" not in manifest or not manifest["segments"]:
        raise DatasetError(f"{path}: expected a non-empty 'segments' list")
    if "iteration_steps" not in manifest:
        raise DatasetError(f"{path}: expected 'iteration_steps' (steps per collection iteration)")
    return manifest


def replay_budgets(segments: list[dict], iteration_steps: int, size: int | None) -> list[tuple[int, int]]:
    """Budgets ``(segment index, steps)``: each segment cut into rlkit-like iterations.

    With ``size``, the segment step counts are rescaled to sum to ``size`` (largest remainder), so a
    smaller file keeps the buffer's proportions.
    """
    counts = np.array([int(s["steps"]) for s in segments], np.int64)
    if size is not None:
        exact = counts * (size / counts.sum())
        scaled = np.floor(exact).astype(np.int64)
        rest = size - scaled.sum()
        order = np.argsort(-(exact - scaled), kind="stable")
        scaled[order[:rest]] += 1
        counts = scaled
    budgets = []
    for i, c in enumerate(counts):
        while c > 0:
            b = int(min(c, iteration_steps))
            budgets.append((i, b))
            c -= b
    return budgets


def policy_shas(task: Task, policy_dir=None, generator_version: str = GENERATOR_VERSION) -> list[str]:
    """sha256 of every policy a dataset is made from (raises PolicyNotShippedError if one is missing)."""
    kind, env = task.kind, task.env.name
    if kind == "random":
        return ["random"]
    if policy_dir is None:
        policy_dir = policy_io.policy_dir_for(generator_version)
    if kind in ("medium", "expert"):
        return [policy_io.load_policy(env, kind, policy_dir)[0].sha256()]
    if kind == "medium-expert":
        return [policy_io.load_policy(env, k, policy_dir)[0].sha256() for k in ("medium", "expert")]
    segments = load_replay_manifest(env, policy_dir)["segments"]
    return [
        "random" if s["policy"] == "random" else policy_io.load_policy(env, s["policy"], policy_dir)[0].sha256()
        for s in segments
    ]


def recipe(
    task: Task,
    size: int | None,
    seed: int,
    max_episode_steps: int,
    shas: list[str],
    generator_version: str = GENERATOR_VERSION,
) -> str:
    """Everything the bytes depend on (num_envs does not: units are seeded by index), as JSON.
    A cached file whose recipe differs is stale."""
    import gymnasium
    import mujoco

    return json.dumps(
        {
            "generator": "cocoa_jax",
            "generator_version": generator_version,
            "task": task.name,
            "size": size,
            "seed": seed,
            "max_episode_steps": max_episode_steps,
            "policies": shas,
            "simulator": f"gymnasium {gymnasium.__version__} / mujoco {mujoco.__version__} (C)",
        },
        sort_keys=True,
    )


def _replay_policies(env: str, segments: list[dict], policy_dir) -> tuple[list, list[str]]:
    """Each medium-replay segment's policy (None: uniform random) and sha256."""
    loaded = [
        None if s["policy"] == "random" else policy_io.load_policy(env, s["policy"], policy_dir)[0] for s in segments
    ]
    return loaded, ["random" if p is None else p.sha256() for p in loaded]


def build_arrays(
    task: Task,
    size: int | None = None,
    *,
    seed: int = 0,
    num_envs: int = 16,
    max_episode_steps: int = 1000,
    policy_dir=None,
    progress: Callable[[int], object] | None = None,
    workers: int = 1,
    generator_version: str = GENERATOR_VERSION,
    parts: tuple[dict[str, np.ndarray], dict[str, np.ndarray]] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Collect the arrays of one dataset and its metadata (no file written). ``workers``: collection
    processes (the arrays do not depend on it). ``policy_dir`` None: ``generator_version``'s policies.
    ``parts``: for medium-expert, the medium and expert arrays of this size and seed already collected
    (the same collections as the medium and expert datasets), which are stitched instead of recollected."""
    env, kind = task.env.name, task.kind
    if policy_dir is None and kind != "random":
        policy_dir = policy_io.policy_dir_for(generator_version)
    if kind not in DATASET_KINDS:
        raise DatasetError(f"task {task.name!r}: cocoa_jax generates only {list(DATASET_KINDS)}, not {kind!r}")

    def cfg(k: str) -> CollectConfig:
        return CollectConfig(
            env=env,
            version=task.env_version,
            seed=seed,
            stream=_STREAM[k],
            num_envs=num_envs,
            max_episode_steps=max_episode_steps,
        )

    n = DEFAULT_SIZE if size is None else int(size)
    meta: dict[str, Any] = {}
    if kind == "random":
        arrays = collect(cfg(kind), [None], num_transitions=n, progress=progress, workers=workers)
        meta["policy_card"] = json.dumps(
            {
                "env": env,
                "name": "random",
                "actions": "uniform in [-1, 1]",
                "action_log_prob": -task.env.act_dim * float(np.log(2.0)),
            }
        )
        shas = ["random"]
    elif kind in ("medium", "expert"):
        policy, card = policy_io.load_policy(env, kind, policy_dir)
        arrays = collect(cfg(kind), [policy], num_transitions=n, progress=progress, workers=workers)
        meta.update(
            algorithm="SAC",
            iteration=np.int32(card.training_step),
            policy=policy.d4rl_metadata(),
            policy_card=card.to_json(),
        )
        shas = [policy.sha256()]
    elif kind == "medium-replay":
        manifest = load_replay_manifest(env, policy_dir)
        policies, shas = _replay_policies(env, manifest["segments"], policy_dir)
        budgets = replay_budgets(manifest["segments"], int(manifest["iteration_steps"]), size)
        arrays = collect(cfg(kind), policies, budgets=budgets, progress=progress, workers=workers)
        _, medium_card = policy_io.load_policy(env, "medium", policy_dir)
        meta.update(
            algorithm="SAC",
            iteration=np.int32(medium_card.training_step),
            policy_card=medium_card.to_json(),
            replay_manifest=json.dumps(manifest, sort_keys=True),
        )
    else:  # medium-expert: D4RL stitched its medium and expert files; we rebuild both the same way
        loaded = [policy_io.load_policy(env, k, policy_dir) for k in ("medium", "expert")]  # fail before collecting
        if parts is None:
            (medium, _), (expert, _) = loaded
            parts = (
                collect(cfg("medium"), [medium], num_transitions=n, progress=progress, workers=workers),
                collect(cfg("expert"), [expert], num_transitions=n, progress=progress, workers=workers),
            )
        cards = [json.loads(c.to_json()) for _, c in loaded]
        shas = [p.sha256() for p, _ in loaded]
        arrays = stitch(parts[0], parts[1], max_size=2 * n)
        meta.update(algorithm="SAC", policy_card=json.dumps(cards, sort_keys=True))

    text = recipe(task, size, seed, max_episode_steps, shas, generator_version)
    meta.update(
        generator="cocoa_jax",
        generator_version=generator_version,
        task=task.name,
        env_name=env,
        env_version=task.env_version,
        dataset_kind=kind,
        seed=np.int64(seed),
        num_envs=np.int64(num_envs),
        max_episode_steps=np.int64(max_episode_steps),
        recipe=text,
        recipe_sha256=hashlib.sha256(text.encode()).hexdigest(),
    )
    return arrays, meta


def generate(
    task: str | Task,
    path: str | pathlib.Path,
    size: int | None = None,
    *,
    seed: int = 0,
    num_envs: int = 16,
    max_episode_steps: int = 1000,
    policy_dir=None,
    progress: bool | Callable[[int], object] = False,
    workers: int = 1,
    generator_version: str = GENERATOR_VERSION,
    parts: tuple[dict[str, np.ndarray], dict[str, np.ndarray]] | None = None,
) -> pathlib.Path:
    """Generate ``task`` (e.g. ``"hopper-medium-v2"``) into ``path``. ``size``: rows (None: 1M; for
    medium-replay, the buffer's own size; medium-expert: each part, capped at 2x). ``workers``:
    collection processes; the file's bytes do not depend on it."""
    task = parse_task(task) if isinstance(task, str) else task
    bar = None
    callback = progress if callable(progress) else None
    if progress is True:
        from tqdm import tqdm

        total = (
            None
            if task.kind == "medium-replay" and size is None
            else ((2 if task.kind == "medium-expert" else 1) * (size or DEFAULT_SIZE))
        )
        bar = tqdm(total=total, desc=f"generating {task.name}", unit="step", unit_scale=True)
        callback = bar.update
    try:
        arrays, meta = build_arrays(
            task,
            size,
            seed=seed,
            num_envs=num_envs,
            max_episode_steps=max_episode_steps,
            policy_dir=policy_dir,
            progress=callback,
            workers=workers,
            generator_version=generator_version,
            parts=parts,
        )
    finally:
        if bar is not None:
            bar.close()
    return write_d4rl_hdf5(path, to_d4rl_layout(arrays), meta)


def episode_returns(rewards: np.ndarray, terminals: np.ndarray, timeouts: np.ndarray) -> np.ndarray:
    """Returns of the complete episodes (ending in a terminal or timeout); the cut final one is left out."""
    ends = np.flatnonzero(terminals | timeouts)
    csum = np.concatenate([[0.0], np.cumsum(rewards.astype(np.float64))])
    starts = np.concatenate([[0], ends[:-1] + 1])
    return csum[ends + 1] - csum[starts]


def dataset_summary(path_or_raw, env: str | None = None) -> dict[str, Any]:
    """Transitions, episodes, mean ± std return and D4RL-normalised return of complete episodes."""
    from cocoa_jax.data import load_d4rl_hdf5

    raw = load_d4rl_hdf5(path_or_raw) if not hasattr(path_or_raw, "observations") else path_or_raw
    env = env or str(raw.metadata.get("env_name"))
    returns = episode_returns(raw.rewards, raw.terminals, raw.timeouts)
    ends = raw.terminals | raw.timeouts
    partial = int(not ends[-1])
    norm = normalized_score(env, returns) if len(returns) else np.array([np.nan])
    return {
        "source": raw.source,
        "env": env,
        "transitions": len(raw),
        "episodes": int(len(returns)) + partial,
        "complete_episodes": int(len(returns)),
        "terminals": int(raw.terminals.sum()),
        "timeouts": int(raw.timeouts.sum()),
        "return_mean": float(np.mean(returns)) if len(returns) else float("nan"),
        "return_std": float(np.std(returns)) if len(returns) else float("nan"),
        "normalized_mean": float(np.mean(norm)),
        "normalized_std": float(np.std(norm)),
        "generator": str(raw.metadata.get("generator", "d4rl")),
    }
