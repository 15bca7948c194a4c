"""Lane-group throughput: the trainer's epoch for C cells × S seeds as lanes of one program.

Each cell has its own random dataset of ``--dataset_size`` rows (concatenated, as the trainer does for
the tasks of one env) and, where the algorithm has lane fields, its own value of the first one (traced
per lane); +COCOA and MOPO/MOBILE lanes carry random-init frozen models per (cell, seed) slot. Timed is
``train.epoch.make_epoch_fn(..., lanes=True)`` over ``--updates`` updates (model rollouts included for
MOPO/MOBILE, whose ``--updates`` must be a multiple of 1000), compiled once and run ``--repeats`` times
(best reported). The one-cell row runs the program the trainer runs for a cell alone (``lanes=False``,
S seeds): the baseline of the same run. Reported per row: updates/s per lane and in aggregate, and the
aggregate's gain over the one-cell program.

CPU check:  python -m experiments.bench_lanes --tiny --algos=iql --cells=1,2 --seeds=2 --updates=20 --repeats=1
GPU:        python -m experiments.bench_lanes --algos=iql,cql,mopo,mobile --cells=1,5,10 --out=lanes.json
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from cocoa_jax import algos
from cocoa_jax.cocoa.anchors import precompute_dataset_anchors
from cocoa_jax.run_io import atomic_write_json
from cocoa_jax.train.epoch import Carry, init_buffer, make_epoch_fn, seed_copies
from cocoa_jax.train.lanes import LaneIndex, with_values
from experiments import bench_train

FLAGS = flags.FLAGS
flags.DEFINE_list("cells", ["1", "5"], "cells per program (each with S seeds)")
# --algos, --variants, --seeds, --updates, --batch_size, --env, --dataset_size, --task, --precision,
# --compute_dtype, --repeats, --tiny and --out are bench_train's flags.


def _lane_values(name: str, cells: int) -> dict[str, np.ndarray]:
    """The first lane field of ``name``, spread over the cells (per cell; empty without lane fields)."""
    fields = algos.lane_fields(name)
    if not fields or cells == 1:
        return {}
    base = float(getattr(algos.make_config(name), fields[0]) or 0.7)  # IQL's expectile: None -> 0.7
    return {fields[0]: np.linspace(0.8 * base, min(1.2 * base, 0.95 if fields[0] == "expectile" else 1e9), cells)}


def _setup(name: str, variant: str, cells: int, seeds: int):
    """The algorithm, the lanes' initial carry, the concatenated data, the slots' anchors and the index."""
    obs_dim, act_dim = bench_train.DIMS[FLAGS.env]
    cocoa = variant == "cocoa"
    config = bench_train._config(name, cocoa, FLAGS.tiny, 1, FLAGS.compute_dtype)
    lanes = cells * seeds
    root = jax.random.PRNGKey(0)
    n = FLAGS.dataset_size
    parts = [bench_train._dataset(jax.random.fold_in(root, 100 + c), n, obs_dim, act_dim) for c in range(cells)]
    data = jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
    cocoa_states, anchor_fn, anchors = None, None, None
    if cocoa or algos.run_defaults(name).needs_dynamics:
        cocoa_states, seeker = bench_train._cocoa_states(
            jax.random.split(jax.random.fold_in(root, 2), lanes), obs_dim, act_dim, FLAGS.tiny, seeker_too=cocoa
        )
        anchor_fn = algos.default_anchor_fn(config, act_dim, seeker=seeker) if cocoa else None
    alg = algos.make_algorithm(name, obs_dim, act_dim, config=config, anchor_fn=anchor_fn)
    if cocoa:  # slot l = lane l here: each (cell, seed) its own models over its cell's rows
        assert anchor_fn is not None
        cell_of = np.repeat(np.arange(cells), seeds)
        obs = jnp.stack([parts[c].observations for c in cell_of])
        nxt = jnp.stack([parts[c].next_observations for c in cell_of])
        anchors = jax.jit(jax.vmap(lambda cs, o, x: precompute_dataset_anchors(anchor_fn, cs, o, x)))(
            cocoa_states, obs, nxt
        )
    values = {k: jnp.asarray(np.repeat(v, seeds), jnp.float32) for k, v in _lane_values(name, cells).items()}
    index = LaneIndex(
        start=jnp.asarray(np.repeat(np.arange(cells) * n, seeds), jnp.int32),
        size=jnp.full((lanes,), n, jnp.int32),
        slot=jnp.arange(lanes, dtype=jnp.int32),
        values=values,
    )
    return alg, cocoa_states, data, anchors, index


def _carry(alg, keys, cocoa_states, data, values):
    agent = jax.jit(jax.vmap(lambda k, cs, v: with_values(alg, v).init(k, cs)))(keys, cocoa_states, values)
    buffer = init_buffer(alg, jax.tree.map(lambda x: x[0], agent), data)
    if buffer is None:
        return Carry(agent)
    return Carry(agent, seed_copies(buffer, keys.shape[0]))


def _time(epoch, carry, args) -> tuple[float, float]:
    """(compile + first run seconds, best run seconds)."""
    t0 = time.perf_counter()
    carry, m = epoch(carry, *args)
    jax.block_until_ready((carry, m))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(FLAGS.repeats):
        t0 = time.perf_counter()
        carry, m = epoch(carry, *args)
        jax.block_until_ready((carry, m))
        best = min(best, time.perf_counter() - t0)
    return first, best


def bench_one(name: str, variant: str, cells: int, seeds: int) -> dict:
    alg, cocoa_states, data, anchors, index = _setup(name, variant, cells, seeds)
    lanes = cells * seeds
    keys = jax.random.split(jax.random.PRNGKey(1), lanes)
    with jax.default_matmul_precision(FLAGS.precision):
        carry = _carry(alg, keys, cocoa_states, data, index.values)
        # one cell: the program the trainer runs for a cell alone (per-seed anchors, no lane index)
        several = cells > 1
        epoch = make_epoch_fn(alg, FLAGS.updates, FLAGS.batch_size, anchors is not None, several)
        first, best = _time(epoch, carry, (data, anchors, keys, index) if several else (data, anchors, keys))
    per_lane = FLAGS.updates / best
    return {
        "algo": name,
        "variant": variant,
        "cells": cells,
        "seeds": seeds,
        "lanes": lanes,
        "traced_fields": sorted(index.values),
        "updates": FLAGS.updates,
        "compile_and_first_s": round(first, 2),
        "run_s": round(best, 4),
        "updates_per_s_per_lane": round(per_lane, 1),
        "updates_per_s_aggregate": round(per_lane * lanes, 1),
    }


def main(argv):
    del argv
    rows = []
    for name in FLAGS.algos:
        for variant in FLAGS.variants:
            base = None
            for c in map(int, FLAGS.cells):
                row = bench_one(name, variant, c, int(FLAGS.seeds[0]))
                base = row if c == 1 else base
                if base is not None:
                    row["aggregate_gain_over_one_cell"] = round(
                        row["updates_per_s_aggregate"] / base["updates_per_s_aggregate"], 2
                    )
                rows.append(row)
                print(
                    f"{name:7s} {variant:6s} cells {c:3d} × seeds {row['seeds']}: "
                    f"{row['updates_per_s_per_lane']:10.1f} updates/s per lane, "
                    f"{row['updates_per_s_aggregate']:11.1f} in all, x{row.get('aggregate_gain_over_one_cell', 1.0)}",
                    flush=True,
                )
                _write(rows)


def _write(rows):
    """Rewrites the JSON after every row, so a run stopped early keeps the rows it measured."""
    if FLAGS.out:
        dev = jax.devices()[0]
        record = {"device": f"{dev.platform} {dev.device_kind}", "precision": FLAGS.precision, "rows": rows}
        atomic_write_json(FLAGS.out, record)


if __name__ == "__main__":
    app.run(main)
