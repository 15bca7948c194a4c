"""Benchmark: train the forward dynamics ensemble to early stop on a 1M-transition dataset, 1 and S seeds.

Reports wall time with and without compilation, epochs per seed, seconds per epoch and the holdout MSE
reached (mean of the elites' best holdout MSE, OfflineRL-Kit's logged "holdout_loss").

Dataset: ``--dataset=PATH`` (a D4RL-layout HDF5 file, read with ``cocoa_jax.data.d4rl.load_d4rl_hdf5`` and
OfflineRL-Kit's qlearning convention), or by default uniform-random-action Hopper-v4 rollouts generated
on the host with C MuJoCo (D4RL's "random" kind), across processes, cached as D4RL HDF5 at ``--cache``.

  python -m experiments.bench_dynamics --out=/tmp/bench_dynamics.json
  # CPU smoke run:
  python -m experiments.bench_dynamics --num_transitions=20000 --hidden=32,32 --max_epochs=3 --seeds=1,2
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import pathlib
import platform
import time

import numpy as np
from absl import app, flags

_DATASET = flags.DEFINE_string("dataset", None, "D4RL-format HDF5 file; default: generated random hopper data")
_CACHE = flags.DEFINE_string(
    "cache", "/tmp/cocoa_jax_bench/hopper_random_{n}.hdf5", "where the generated dataset is cached ({n} = size)"
)
_N = flags.DEFINE_integer("num_transitions", 1_000_000, "rows to generate when --dataset is not given")
_WORKERS = flags.DEFINE_integer("workers", 0, "processes generating rollouts (0 = all cores)")
_ENV_BACKEND = flags.DEFINE_enum(
    "env_backend",
    "mujoco",
    ["mujoco", "gymnasium"],
    "mujoco: Hopper-v4's step written on C MuJoCo with gymnasium's hopper.xml (needs no gymnasium renderer "
    "deps); gymnasium: gymnasium.make('Hopper-v4')",
)
_SEEDS = flags.DEFINE_list("seeds", ["1", "4"], "seed counts to benchmark (1 runs the unbatched program)")
_SEED = flags.DEFINE_integer("seed", 0, "PRNG seed")
_HIDDEN = flags.DEFINE_list("hidden", ["200", "200", "200", "200"], "hidden widths")
_MEMBERS = flags.DEFINE_integer("num_members", 7, "ensemble members")
_ELITES = flags.DEFINE_integer("num_elites", 5, "elites")
_BATCH = flags.DEFINE_integer("batch_size", 256, "rows per member per minibatch")
_MAX_EPOCHS = flags.DEFINE_integer("max_epochs", None, "epoch cap (default none: train to early stop)")
_REVERT = flags.DEFINE_bool("revert_each_epoch", True, "COCOA's per-epoch revert to the best weights")
_MAX_ROWS = flags.DEFINE_integer(
    "max_rows", None, "fit on this many of the transitions, a fixed random subset (default: all of them)"
)
_UNROLL = flags.DEFINE_integer("scan_unroll", 1, "lax.scan unroll of the minibatch loop")
_PRECISION = flags.DEFINE_enum(
    "matmul_precision", "default", ["default", "high", "highest"], "jax_default_matmul_precision (TF32 = default)"
)
_PROGRESS = flags.DEFINE_bool("progress", True, "tqdm bar per epoch")
_OUT = flags.DEFINE_string("out", None, "write results as JSON here")


# --------------------------------------------------------------------------------------------------
# Random-policy hopper data (host, C MuJoCo)
# --------------------------------------------------------------------------------------------------


class _HopperV4:
    """gymnasium Hopper-v4 step/reset on C MuJoCo (frame_skip 4, reset noise 5e-3, healthy ranges of v4)."""

    def __init__(self, seed: int):
        import importlib.util

        import mujoco

        spec = importlib.util.find_spec("gymnasium")
        if spec is None or not spec.submodule_search_locations:
            raise RuntimeError("bench_dynamics: gymnasium is needed for its hopper.xml (pip install gymnasium)")
        xml = pathlib.Path(spec.submodule_search_locations[0]) / "envs" / "mujoco" / "assets" / "hopper.xml"
        self.mj = mujoco
        self.model = mujoco.MjModel.from_xml_path(str(xml))
        self.data = mujoco.MjData(self.model)
        self.init_qpos, self.init_qvel = self.data.qpos.copy(), self.data.qvel.copy()
        self.rng = np.random.default_rng(seed)
        self.dt = self.model.opt.timestep * 4

    def _obs(self):
        return np.concatenate([self.data.qpos[1:], np.clip(self.data.qvel, -10.0, 10.0)])

    def reset(self):
        m, d = self.model, self.data
        d.qpos[:] = self.init_qpos + self.rng.uniform(-5e-3, 5e-3, m.nq)
        d.qvel[:] = self.init_qvel + self.rng.uniform(-5e-3, 5e-3, m.nv)
        self.mj.mj_forward(m, d)
        return self._obs()

    def step(self, action):
        d = self.data
        x_before = d.qpos[0]
        d.ctrl[:] = action
        for _ in range(4):
            self.mj.mj_step(self.model, d)
        self.mj.mj_rnePostConstraint(self.model, d)
        reward = (d.qpos[0] - x_before) / self.dt + 1.0 - 1e-3 * float(np.sum(np.square(action)))
        z, angle = d.qpos[1], d.qpos[2]
        state = np.concatenate([d.qpos, d.qvel])[2:]
        healthy = bool(np.all((state > -100) & (state < 100)) and z > 0.7 and -0.2 < angle < 0.2)
        return self._obs(), reward, not healthy


class _GymHopper:
    def __init__(self, seed: int):
        import gymnasium as gym

        self.env = gym.make("Hopper-v4").unwrapped  # the 1000-step limit is applied by the caller
        self.seed = seed
        self.first = True

    def reset(self):
        obs, _ = self.env.reset(seed=self.seed if self.first else None)
        self.first = False
        return obs

    def step(self, action):
        obs, reward, terminated, _, _ = self.env.step(action)
        return obs, reward, terminated


def _rollouts(args) -> dict:
    """Worker: ``n`` steps of uniform random actions, episodes of at most 1000 steps."""
    n, seed, backend = args
    env = _HopperV4(seed) if backend == "mujoco" else _GymHopper(seed)
    rng = np.random.default_rng(seed + 1)
    out = {k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")}
    obs, t = env.reset(), 0
    for i in range(n):
        act = rng.uniform(-1.0, 1.0, 3).astype(np.float32)
        nxt, rew, term = env.step(act)
        t += 1
        timeout = (t >= 1000 or i == n - 1) and not term  # the chunk's last row ends a cut episode
        for k, v in zip(out, (obs, act, rew, nxt, term, timeout)):
            out[k].append(v)
        obs = nxt
        if term or timeout:
            obs, t = env.reset(), 0
    return {k: np.asarray(v, np.float32 if k not in ("terminals", "timeouts") else bool) for k, v in out.items()}


def generate_hopper_random(path: pathlib.Path, n: int, workers: int, seed: int, backend: str) -> None:
    from cocoa_jax.data.d4rl import write_d4rl_hdf5

    workers = max(1, min(workers or os.cpu_count() or 1, n))
    sizes = [n // workers + (i < n % workers) for i in range(workers)]
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(workers) as pool:  # spawn: never fork a process that holds JAX threads
        parts = pool.map(_rollouts, [(s, seed * 1000 + i, backend) for i, s in enumerate(sizes)])
    data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    write_d4rl_hdf5(path, data, metadata={"env": "Hopper-v4", "policy": "uniform random", "backend": backend})
    print(
        f"generated {n} hopper random transitions with {workers} workers in {time.perf_counter() - t0:.1f}s -> {path}"
    )


def load_transitions(path: str) -> tuple:
    from cocoa_jax.data.d4rl import load_d4rl_hdf5
    from cocoa_jax.data.qlearning import qlearning_dataset

    raw = load_d4rl_hdf5(path)
    t = qlearning_dataset(raw, "stored_next")  # OfflineRL-Kit's loader (MOPO/MOBILE dynamics)
    return t.observations, t.actions, t.next_observations, t.rewards


# --------------------------------------------------------------------------------------------------
# Benchmark
# --------------------------------------------------------------------------------------------------


def main(argv):
    del argv
    import jax

    jax.config.update("jax_default_matmul_precision", _PRECISION.value)
    from cocoa_jax import dynamics as dyn

    if _DATASET.value:
        path = _DATASET.value
    else:
        path = pathlib.Path(_CACHE.value.format(n=_N.value))
        if not path.is_file():
            path.parent.mkdir(parents=True, exist_ok=True)
            generate_hopper_random(path, _N.value, _WORKERS.value, _SEED.value, _ENV_BACKEND.value)
    obs, act, next_obs, rew = load_transitions(str(path))
    if _MAX_ROWS.value is not None and _MAX_ROWS.value < obs.shape[0]:
        keep = np.sort(np.random.default_rng(_SEED.value).choice(obs.shape[0], _MAX_ROWS.value, replace=False))
        obs, act, next_obs, rew = (x[keep] for x in (obs, act, next_obs, rew))
    inputs, targets = dyn.make_forward_data(obs, act, next_obs, rew)
    hidden = tuple(int(h) for h in _HIDDEN.value)
    # Kit's per-layer decays for 4 hidden layers; other depths (smoke runs) spread them linearly
    wd = (
        (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
        if len(hidden) == 4
        else tuple(float(x) for x in np.linspace(2.5e-5, 7.5e-5, len(hidden))) + (1e-4,)
    )
    cfg = dyn.forward_config(
        obs.shape[1],
        act.shape[1],
        hidden=hidden,
        weight_decays=wd,
        num_members=_MEMBERS.value,
        num_elites=_ELITES.value,
        batch_size=_BATCH.value,
        max_epochs=_MAX_EPOCHS.value,
        revert_each_epoch=_REVERT.value,
    )
    data = (jax.numpy.asarray(inputs), jax.numpy.asarray(targets))
    n = inputs.shape[0]
    steps_per_epoch = -(-(n - dyn.holdout_size(cfg, n)) // cfg.batch_size)
    print(f"dataset {path}: {n} transitions, obs {obs.shape[1]}, act {act.shape[1]}; {steps_per_epoch} steps/epoch")
    print(f"device {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}")

    results = []
    for s in (int(x) for x in _SEEDS.value):
        num_seeds = None if s == 1 else s
        t0 = time.perf_counter()
        model, info = dyn.train_ensemble(
            cfg,
            data,
            jax.random.PRNGKey(_SEED.value),
            num_seeds=num_seeds,
            progress=_PROGRESS.value,
            scan_unroll=_UNROLL.value,
            desc=f"{s} seed(s)",
        )
        wall = time.perf_counter() - t0
        epochs = np.atleast_1d(info["epochs"])
        results.append(
            {
                "seeds": s,
                "wall_s_incl_compile": wall,
                "wall_s_excl_compile": info["setup_s"] + info["train_s"],
                "compile_s": info["compile_s"],
                "epochs_per_seed": epochs.tolist(),
                "host_epochs": int(epochs.max()),  # epochs the vmapped program ran (the slowest seed)
                "s_per_epoch": info["train_s"] / int(epochs.max()),
                "sgd_steps_per_s_per_seed": steps_per_epoch * int(epochs.max()) / info["train_s"],
                "holdout_mse_per_seed": np.atleast_1d(info["holdout_mse"]).tolist(),
                "holdout_mse_mean": float(np.mean(info["holdout_mse"])),
                "holdout_mse_members": np.asarray(info["holdout_losses"]).tolist(),
                # [epochs, seeds]: the elites' mean holdout MSE after each epoch (the bar's)
                "elite_holdout_mse_per_epoch": dyn.elite_holdout_mse(info["history"]["holdout_mse"], cfg.num_elites)
                .reshape(len(info["history"]["holdout_mse"]), -1)
                .tolist(),
            }
        )
        del model

    hdr = (
        f"{'seeds':>5} {'incl.compile s':>14} {'excl.compile s':>14} {'compile s':>9} {'epochs':>14} {'s/epoch':>8} "
        f"{'holdout MSE':>12}"
    )
    print(hdr)
    for r in results:
        ep = ",".join(str(e) for e in r["epochs_per_seed"])
        print(
            f"{r['seeds']:>5} {r['wall_s_incl_compile']:>14.1f} {r['wall_s_excl_compile']:>14.1f} "
            f"{r['compile_s']:>9.1f} {ep:>14} {r['s_per_epoch']:>8.3f} {r['holdout_mse_mean']:>12.5f}"
        )
    if _OUT.value:
        meta = {
            "dataset": str(path),
            "transitions": int(n),
            "max_rows": _MAX_ROWS.value,
            "steps_per_epoch": steps_per_epoch,
            "device": jax.devices()[0].device_kind,
            "backend": jax.default_backend(),
            "jax": jax.__version__,
            "host": platform.node(),
            "config": cfg.to_dict(),
            "matmul_precision": _PRECISION.value,
            "scan_unroll": _UNROLL.value,
        }
        pathlib.Path(_OUT.value).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(_OUT.value).write_text(json.dumps({"meta": meta, "results": results}, indent=2))
        print(f"wrote {_OUT.value}")


if __name__ == "__main__":
    app.run(main)
