"""Helpers shared by several test files: a tiny hopper dataset, a run's metric rows, its final states, a fake
SAC run to select behaviour policies from."""

import json

import jax
import jax.numpy as jnp
import numpy as np

from cocoa_jax import algos, data
from cocoa_jax.run_io import CheckpointStore


def write_tiny_hopper(path, reward_shift=0.0, rows=600):
    """A small hopper dataset in D4RL layout (random actions with a drift, so returns differ); ``rows`` a
    multiple of its 50-step episodes."""
    rng = np.random.default_rng(0)
    n, ep = rows, 50
    obs = rng.normal(size=(n, 11)).astype(np.float32)
    next_obs = obs + 0.1 * rng.normal(size=(n, 11)).astype(np.float32)
    obs[1:] = np.where((np.arange(1, n) % ep == 0)[:, None], obs[1:], next_obs[:-1])
    timeouts = np.arange(n) % ep == ep - 1
    data.write_d4rl_hdf5(
        path,
        {
            "observations": obs,
            "next_observations": next_obs,
            "actions": rng.uniform(-1, 1, size=(n, 3)).astype(np.float32),
            "rewards": (rng.normal(size=n) + np.repeat(np.arange(n // ep), ep) + reward_shift).astype(np.float32),
            "terminals": np.zeros(n, bool),
            "timeouts": timeouts,
        },
        {"env_name": "hopper"},
    )
    return path


# The TrainConfig fields of a two-seed, two-epoch CPU run on tiny data, which trainer tests start from.
TINY_RUN = dict(
    num_seeds=2,
    epochs=2,
    steps_per_epoch=5,
    batch_size=16,
    eval_episodes=2,
    eval_every=1,
    last_k=1,
    eval_backend="cpu",
)


def write_hopper_tasks(directory):
    """hopper-medium-v2 (600 rows) and hopper-medium-replay-v2 (400 rows, other rewards) as D4RL files in
    ``directory``: what a run finds by task name with ``$D4RL_DATASET_DIR`` set to it."""
    write_tiny_hopper(directory / "hopper_medium-v2.hdf5")
    write_tiny_hopper(directory / "hopper_medium_replay-v2.hdf5", reward_shift=3.0, rows=400)
    return directory


def log_rows(workdir):
    """The rows of a run's ``metrics.jsonl``, one dict per logged epoch."""
    return [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]


def final_states(cfg, workdir, act_dim=3, obs_dim=11):
    """The per-seed training states and the metadata of a run's latest checkpoint."""
    algo = algos.make_algorithm(cfg.algo, obs_dim, act_dim, config=cfg.algo_config())
    template = jax.eval_shape(jax.vmap(algo.init), jax.random.split(jax.random.key(0), cfg.num_seeds))
    last_k = cfg.last_k

    def stack(n):
        return jax.eval_shape(
            lambda s: jax.tree.map(lambda x: jnp.zeros((n,) + x.shape, x.dtype), algo.policy_params(s).actor), template
        )

    # A checkpoint holds the actor buffers only as far as they are filled: the last-k snapshots taken
    # so far and the pending curve group.
    def shapes(meta):
        taken = min(last_k, max(0, meta["epoch"] - (cfg.epochs - last_k)))
        return {"states": template, "snapshots": stack(taken), "curve": stack(len(meta["pending_evals"]))}

    tree, meta = CheckpointStore(workdir / "checkpoints").restore_latest(shapes)
    return tree["states"], meta


def fake_sac_run(run, returns, env_step, histogram):
    """A hopper SAC run directory of tiny checkpoints (checkpoint i saved at ``env_step(i)`` env steps, its
    log line holding ``histogram(i)``) and the screen ``select.evaluate_checkpoints`` would give for
    ``returns``."""
    from cocoa_jax import networks
    from cocoa_jax.behavior import sac

    cfg = sac.SACConfig(env="hopper", hidden_dims=(8, 8))
    actor = networks.make_actor(networks.NetConfig(hidden_dims=(8, 8)), 3)
    run.mkdir(exist_ok=True)
    with open(run / "train_log.jsonl", "w") as f:
        for i in range(len(returns)):
            sac.save_checkpoint(run, i, env_step(i), actor.init(jax.random.key(i), jnp.zeros((1, 11))), cfg)
            f.write(json.dumps({"checkpoint": i, "buffer_histogram": histogram(i)}) + "\n")
    return [
        {"checkpoint": i, "return_mean": r, "return_std": 1.0, "deterministic_mean": r} for i, r in enumerate(returns)
    ]


def jaxpr_eqns(jaxpr, primitive: str) -> list:
    """Every equation of one primitive in a jaxpr and its sub-jaxprs (custom_vjp bodies, pjit, ...)."""
    found = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == primitive:
            found.append(eqn)
        for p in eqn.params.values():
            for sub in p if isinstance(p, (list, tuple)) else [p]:
                inner = getattr(sub, "jaxpr", None)
                if inner is not None:
                    found += jaxpr_eqns(getattr(inner, "jaxpr", inner), primitive)
    return found


def jaxpr_dots(jaxpr) -> list:
    """Every dot_general of a jaxpr and its sub-jaxprs."""
    return jaxpr_eqns(jaxpr, "dot_general")
