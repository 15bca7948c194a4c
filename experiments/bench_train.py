"""Training-throughput benchmark: BC / CQL / IQL / MOPO / MOBILE, alone and +COCOA, vmapped over seeds on one device.

Times ``jit(lax.scan(vmap(update)))`` over ``--updates`` updates on random data of the task's widths
(batches sampled per seed from one shared dataset, as in training). +COCOA's
anchors: by default (``--anchor_mode=precomputed``, as ``experiments.train`` runs) gathered from anchors
precomputed once for the whole dataset; with ``--anchor_mode=online`` the real ``cocoa.anchors``
rollout (random-init anchor seeker and ``cocoa_jax.dynamics`` forward ensemble, h = ``--horizon``)
runs for s and s' in every update. The rows in BENCHMARKS.md up to 2026-12-12 used ``online``.

MOPO and MOBILE run the trainer's own epoch (``train.epoch.make_epoch_fn``: a model rollout every
``rollout_every`` updates, mixed batches) in a random-init forward ensemble, with their per-task settings
for ``--task`` (rollout length, penalty); their rows add the rollout alone (``rollout_s``, vmapped over
the seeds) and its seconds per 1000 updates.

Reported per (algo, variant, seeds): compile time, best-of-``--repeats`` run time, updates/s per seed and
in aggregate, FLOPs per update from XLA's cost analysis of one vmapped update (the scan's own cost
analysis counts its body once), achieved TFLOP/s, the program's memory (``compiled.memory_analysis``) and
the device's peak bytes in use so far (``memory_stats()['peak_bytes_in_use']``, monotone over the run).

CPU check:  python -m experiments.bench_train --tiny --seeds=1,2 --updates=20 --repeats=1
GPU:        python -m experiments.bench_train --out=bench.json   (wheels on PYTHONPATH as in BUILD.md)
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from cocoa_jax import algos
from cocoa_jax.cocoa.anchor_seeker import SeekerConfig
from cocoa_jax.cocoa.anchors import CocoaState, precompute_dataset_anchors
from cocoa_jax.data.buffer import Batch
from cocoa_jax.dynamics import forward_config, init_model
from cocoa_jax.networks import NetConfig
from cocoa_jax.run_io import atomic_write_json
from cocoa_jax.train.epoch import Carry, dataset_rows, init_buffer, make_epoch_fn, scan_mean_metrics

DIMS = {"hopper": (11, 3), "halfcheetah": (17, 6), "walker2d": (17, 6)}

FLAGS = flags.FLAGS
flags.DEFINE_list("algos", ["bc", "cql", "iql"], "algorithms to time")
flags.DEFINE_list("variants", ["alone", "cocoa"], "'alone' and/or 'cocoa'")
flags.DEFINE_list("seeds", ["1", "4", "16"], "numbers of vmapped seeds")
flags.DEFINE_integer("updates", 1000, "updates per timed scan")
flags.DEFINE_integer("batch_size", 256, "batch size per seed")
flags.DEFINE_enum("env", "hopper", list(DIMS), "observation / action widths")
flags.DEFINE_integer("dataset_size", 100_000, "rows of the random dataset (shared by all seeds)")
flags.DEFINE_integer("horizon", 1, "anchor-seeking horizon h for +COCOA")
flags.DEFINE_enum(
    "anchor_dtype", "float32", ["float32", "bfloat16"], "+COCOA: the anchor-seeking step's networks in this dtype"
)
flags.DEFINE_string("task", "hopper-medium-v2", "MOPO / MOBILE: whose per-task settings (rollout length, penalty)")
flags.DEFINE_integer("rollout_length", None, "MOPO / MOBILE: override the task's model rollout length")
flags.DEFINE_enum(
    "anchor_mode",
    "precomputed",
    ["online", "precomputed"],
    "precomputed: anchors of every dataset s and s' once, gathered per batch (what "
    "experiments.train does by default); online: computed in every update",
)
flags.DEFINE_enum(
    "precision",
    "float32",
    ["float32", "tensorfloat32", "bfloat16"],
    "jax.default_matmul_precision for tracing and running",
)
flags.DEFINE_enum(
    "compute_dtype",
    "float32",
    ["float32", "bfloat16"],
    "network trunk compute dtype (NetConfig.compute_dtype; bfloat16 = mixed precision)",
)
flags.DEFINE_bool(
    "fused_head",
    False,
    "+COCOA: the bilinear block's last f/g layer, LayerNorm and product as one custom-VJP function "
    "(NetConfig.fused_head; its GEMMs in --compute_dtype)",
)
flags.DEFINE_enum(
    "fused_head_impl",
    "jnp",
    ["jnp", "pallas"],
    "with --fused_head: jnp (XLA) or pallas (Mosaic GPU kernels, Hopper only; NetConfig.fused_head_impl)",
)
flags.DEFINE_bool(
    "remat_head",
    False,
    "+COCOA, unfused head: f/g's wide outputs recomputed in the backward (NetConfig.remat_head)",
)
flags.DEFINE_bool(
    "compile_only",
    False,
    "compile each program and report its FLOPs and memory (XLA's memory analysis) without running it, "
    "e.g. full-size CQL+COCOA on a CPU",
)
flags.DEFINE_integer("unroll", 1, "lax.scan unroll factor of the update loop (fewer loop iterations per update)")
flags.DEFINE_integer("repeats", 3, "timed runs per config (best is reported)")
flags.DEFINE_bool("tiny", False, "tiny networks and dynamics (CPU smoke run)")
flags.DEFINE_string("out", "", "write results as JSON here")
flags.DEFINE_string(
    "profile_dir",
    "",
    "also trace one more timed run per config here (jax.profiler, perfetto JSON) "
    "and report its GPU kernels per update and device-busy fraction (experiments.trace_stats)",
)


# --------------------------------------------------------------------------------------------------
# Setup
# --------------------------------------------------------------------------------------------------


def _config(name: str, cocoa: bool, tiny: bool, horizon: int, compute_dtype: str = "float32"):
    over = {"cocoa": cocoa, "anchor_horizon": horizon}
    if cocoa:
        over["anchor_dtype"] = FLAGS.anchor_dtype
    if tiny:
        init = "orthogonal" if name == "iql" else "torch"
        over["net"] = NetConfig(cocoa=cocoa, hidden_dims=(32, 32), tr_hidden_dims=(16,), embedding_dim=2, init=init)
    if not algos.run_defaults(name).needs_dynamics:
        return algos.make_config(name, **over).with_net(compute_dtype=compute_dtype)
    if FLAGS.rollout_length is not None:
        over["rollout_length"] = FLAGS.rollout_length
    if tiny:
        over["rollout_batch_size"] = 500
    return algos.paper_config(name, FLAGS.task, **over).with_net(compute_dtype=compute_dtype)


def _cocoa_states(keys, obs_dim: int, act_dim: int, tiny: bool, seeker_too: bool = True):
    """Random-init seeker (``seeker_too``; else None) + forward ensemble per seed (leading [S] axis)."""
    seeker_cfg = SeekerConfig(hidden_dims=(16,) if tiny else (100, 100))
    seeker = seeker_cfg.network(act_dim)
    dyn_cfg = (
        forward_config(obs_dim, act_dim, hidden=(32,), weight_decays=(0.0, 0.0))
        if tiny
        else forward_config(obs_dim, act_dim)
    )

    def one(k):
        k_s, k_d = jax.random.split(k)
        return CocoaState(seeker.init(k_s, jnp.zeros((1, obs_dim))) if seeker_too else None, init_model(k_d, dyn_cfg))

    return jax.vmap(one)(keys), seeker


def _dataset(key, n: int, obs_dim: int, act_dim: int) -> Batch:
    k = jax.random.split(key, 4)
    return Batch(
        observations=jax.random.normal(k[0], (n, obs_dim)),
        actions=jax.random.uniform(k[1], (n, act_dim), minval=-1.0, maxval=1.0),
        rewards=jax.random.normal(k[2], (n,)),
        next_observations=jax.random.normal(k[3], (n, obs_dim)),
        terminals=jnp.zeros((n,)),
    )


def _head_impl(cocoa: bool) -> str:
    """--fused_head_impl where it applies (a fused +COCOA head), else the default (NetConfig refuses it)."""
    return FLAGS.fused_head_impl if FLAGS.fused_head and cocoa else "jnp"


def _make_step(alg, batch_size: int, precomputed: bool):
    """One update for all seeds: per-seed batches from the shared dataset, then vmap(update)."""

    def one_seed(state, data, anchors, key):
        k_idx, k_upd = jax.random.split(key)
        # the trainer's sampler: per-seed precomputed anchors [N, obs], or anchors on the fly (+COCOA)
        return alg.update(
            state, dataset_rows(alg, state, data, anchors if precomputed else None, k_idx, batch_size), k_upd
        )

    def step(states, data, anchors, keys):
        return jax.vmap(one_seed, in_axes=(0, None, 0 if precomputed else None, 0))(states, data, anchors, keys)

    return step


def _make_run(step, updates: int):
    def run(states, data, anchors, keys):  # keys [S]
        per_step = jax.vmap(lambda k: jax.random.split(k, updates), out_axes=1)(keys)  # [U, S]
        # The trainer's loop: metrics averaged over the updates in the carry, not stacked per update.
        return scan_mean_metrics(lambda s, ks: step(s, data, anchors, ks), states, per_step, unroll=FLAGS.unroll)

    return jax.jit(run, donate_argnums=0)


def _flops(cost) -> float | None:
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else None
    if not cost:
        return None
    f = cost.get("flops")
    return float(f) if f is not None and f > 0 else None


def _peak_bytes() -> int | None:
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # some backends do not implement it
        return None
    return None if not stats else stats.get("peak_bytes_in_use")


def _profile(compiled, states, data, anchors, seed_keys, tag: str) -> dict | None:
    """Trace one more run; kernel counts and busy time per update from its perfetto JSON (GPU only)."""
    from experiments import trace_stats

    directory = os.path.join(FLAGS.profile_dir, tag)
    keys = jax.vmap(lambda k: jax.random.fold_in(k, 99))(seed_keys)
    with jax.profiler.trace(directory, create_perfetto_trace=True):
        out = compiled(states, data, anchors, keys)
        jax.block_until_ready(out)
    path = trace_stats.find_perfetto_trace(directory)
    if path is None:
        return None
    stats = trace_stats.device_kernel_stats(path, updates=FLAGS.updates)
    rel = os.path.relpath(path, FLAGS.profile_dir)  # the JSON names no machine path
    return {"path": rel} if stats is None else {"path": rel, **stats}


def _time_rollout(alg, states, data, seed_keys) -> dict:
    """Compile and best-of-``--repeats`` seconds of one model rollout for all seeds (one vmapped call)."""
    roll = jax.jit(jax.vmap(alg.collect.rollout, in_axes=(0, None, 0)))
    keys = jax.vmap(lambda k: jax.random.fold_in(k, 7))(seed_keys)
    t0 = time.perf_counter()
    compiled = roll.lower(states, data, keys).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(states, data, keys))
    times = []
    for _ in range(FLAGS.repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(states, data, keys))
        times.append(time.perf_counter() - t0)
    return {"rollout_compile_s": compile_s, "rollout_s": min(times)}


def _compiled_row(name, variant, num_seeds, cocoa, compile_s, flops, mem) -> dict:
    """--compile_only: what the compiled program needs, not how fast it runs."""
    return {
        "algo": name,
        "variant": variant,
        "seeds": num_seeds,
        "compile_only": True,
        "compute_dtype": FLAGS.compute_dtype,
        "fused_head": FLAGS.fused_head and cocoa,
        "fused_head_impl": _head_impl(cocoa),
        "remat_head": FLAGS.remat_head and cocoa,
        "compile_s": compile_s,
        "gflop_per_update_all_seeds": None if flops is None else flops / 1e9,
        "program_temp_mb": None if mem is None else mem.temp_size_in_bytes / 2**20,
        "program_arg_mb": None if mem is None else mem.argument_size_in_bytes / 2**20,
    }


# --------------------------------------------------------------------------------------------------
# One configuration
# --------------------------------------------------------------------------------------------------


def bench_one(name: str, variant: str, num_seeds: int) -> dict:
    obs_dim, act_dim = DIMS[FLAGS.env]
    cocoa = variant == "cocoa"
    precomputed = cocoa and FLAGS.anchor_mode == "precomputed"
    config = _config(name, cocoa, FLAGS.tiny, FLAGS.horizon, FLAGS.compute_dtype)
    if cocoa:
        config = config.with_net(
            fused_head=FLAGS.fused_head, fused_head_impl=_head_impl(cocoa), remat_head=FLAGS.remat_head
        )
    root = jax.random.PRNGKey(0)
    seed_keys = jax.random.split(root, num_seeds)
    data = _dataset(jax.random.fold_in(root, 1), FLAGS.dataset_size, obs_dim, act_dim)

    anchor_fn, cocoa_states, anchors = None, None, None
    if cocoa or algos.run_defaults(name).needs_dynamics:
        cocoa_states, seeker = _cocoa_states(
            jax.vmap(lambda k: jax.random.fold_in(k, 2))(seed_keys), obs_dim, act_dim, FLAGS.tiny, seeker_too=cocoa
        )
        anchor_fn = algos.default_anchor_fn(config, act_dim, seeker=seeker) if cocoa else None
    alg = algos.make_algorithm(name, obs_dim, act_dim, config=config, anchor_fn=anchor_fn)

    with jax.default_matmul_precision(FLAGS.precision):
        t0 = time.perf_counter()
        if precomputed:
            anchors = jax.jit(
                jax.vmap(
                    lambda cs: precompute_dataset_anchors(anchor_fn, cs, data.observations, data.next_observations)
                )
            )(cocoa_states)
            jax.block_until_ready(anchors)
        precompute_s = time.perf_counter() - t0
        states = jax.vmap(alg.init)(jax.vmap(lambda k: jax.random.fold_in(k, 0))(seed_keys), cocoa_states)
        run_keys = jax.vmap(lambda k: jax.random.fold_in(k, 3))(seed_keys)
        step = _make_step(alg, FLAGS.batch_size, precomputed)
        flops_per_update = _flops(jax.jit(step).lower(states, data, anchors, run_keys).cost_analysis())
        rollout = None
        if alg.collect is None:
            run = _make_run(step, FLAGS.updates)
        else:  # the trainer's epoch: rollouts between scanned blocks of updates on mixed batches
            rollout = _time_rollout(alg, states, data, seed_keys)
            buffer = init_buffer(alg, jax.tree.map(lambda x: x[0], states), data)
            states = Carry(states, jax.tree.map(lambda x: jnp.broadcast_to(x, (num_seeds,) + x.shape).copy(), buffer))
            run = make_epoch_fn(alg, FLAGS.updates, FLAGS.batch_size, precomputed)
        t0 = time.perf_counter()
        compiled = run.lower(states, data, anchors, run_keys).compile()
        compile_s = time.perf_counter() - t0
        mem = compiled.memory_analysis()
        if FLAGS.compile_only:
            return _compiled_row(name, variant, num_seeds, cocoa, compile_s, flops_per_update, mem)

        states, first, m, times = _timed_runs(compiled, states, data, anchors, run_keys, seed_keys)
        trace = None
        if FLAGS.profile_dir:
            trace = _profile(compiled, states, data, anchors, seed_keys, f"{name}_{variant}_S{num_seeds}")

    timing = dict(compile_s=compile_s, precompute_s=precompute_s if precomputed else None, times=times)
    return _row(name, variant, num_seeds, cocoa, alg, timing, flops_per_update, mem, (first, m), trace, rollout)


def _timed_runs(compiled, states, data, anchors, run_keys, seed_keys):
    """The warm-up (first execution), then --repeats timed runs. The warm-up's metrics, the mean over the
    first --updates updates from the initial state, are the ones reported: the timed runs continue from it,
    so theirs depend on --repeats."""
    states, first = compiled(states, data, anchors, run_keys)
    jax.block_until_ready((states, first))
    times, m = [], first
    for r in range(FLAGS.repeats):
        keys = jax.vmap(lambda k: jax.random.fold_in(k, 10 + r))(seed_keys)  # noqa: B023
        t0 = time.perf_counter()
        states, m = compiled(states, data, anchors, keys)
        jax.block_until_ready((states, m))
        times.append(time.perf_counter() - t0)
    return states, first, m, times


def _row(name, variant, num_seeds, cocoa, alg, timing, flops_per_update, mem, metrics, trace, rollout) -> dict:
    """One timed row of the table and the JSON."""
    obs_dim, act_dim = DIMS[FLAGS.env]
    first, last = metrics
    times = timing["times"]
    best = min(times)
    finite = bool(all(np.isfinite(np.asarray(v)).all() for d in (first, last) for v in d.values()))
    row = {
        "algo": name,
        "variant": variant,
        "seeds": num_seeds,
        "env": FLAGS.env,
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "batch_size": FLAGS.batch_size,
        "updates": FLAGS.updates,
        "precision": FLAGS.precision,
        "compute_dtype": FLAGS.compute_dtype,
        "fused_head": FLAGS.fused_head and cocoa,
        "fused_head_impl": _head_impl(cocoa),
        "remat_head": FLAGS.remat_head and cocoa,
        "unroll": FLAGS.unroll,
        "anchor_mode": FLAGS.anchor_mode if cocoa else None,
        "horizon": FLAGS.horizon if cocoa else None,
        "anchor_dtype": FLAGS.anchor_dtype if cocoa else None,
        "tiny": FLAGS.tiny,
        "compile_s": timing["compile_s"],
        "precompute_anchors_s": timing["precompute_s"],
        "run_s": best,
        "run_s_all": times,
        "updates_per_s_per_seed": FLAGS.updates / best,
        "updates_per_s_total": FLAGS.updates * num_seeds / best,
        "gflop_per_update_all_seeds": None if flops_per_update is None else flops_per_update / 1e9,
        "tflop_per_s": None if flops_per_update is None else flops_per_update * FLAGS.updates / best / 1e12,
        "program_temp_mb": None if mem is None else mem.temp_size_in_bytes / 2**20,
        "program_arg_mb": None if mem is None else mem.argument_size_in_bytes / 2**20,
        "peak_bytes_in_use_so_far": _peak_bytes(),
        "metrics_finite": finite,
        "trace": trace,
        **(
            {}
            if rollout is None
            else {
                "rollout_length": alg.config.rollout_length,
                "rollout_batch_size": alg.config.rollout_batch_size,
                "rollout_every": alg.collect.every,
                "model_buffer_rows": alg.collect.capacity,
                "task": FLAGS.task,
                **rollout,
                "rollout_s_per_1000_updates": rollout["rollout_s"] * 1000 / alg.collect.every,
            }
        ),
        # metrics averaged over the first --updates updates from the initial state (the warm-up run) and the
        # seeds: compare precisions on the same data, keys and update count (rows from before 2026-12-21 hold
        # the last timed run's instead, and rows from before 2026-12-13 "final_metrics", the last update's)
        "mean_metrics": {k: float(np.mean(np.asarray(v))) for k, v in first.items()},
        "metrics_of_updates": [1, FLAGS.updates],
    }
    return row


# --------------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------------


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def print_table(rows):
    head = (
        f"{'algo':5} {'variant':7} {'S':>3} {'compile s':>9} {'run s':>8} {'upd/s/seed':>10} {'upd/s tot':>10} "
        f"{'GFLOP/upd':>9} {'TFLOP/s':>8} {'temp MB':>8} {'peak MB':>8} {'roll s/1k':>9} ok"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        if "error" in r:
            print(f"{r['algo']:5} {r['variant']:7} {r['seeds']:>3} FAILED: {r['error'][:120]}")
            continue
        if r.get("compile_only"):
            print(
                f"{r['algo']:5} {r['variant']:7} {r['seeds']:>3} {r['compile_s']:>9.2f} {'-':>8} {'-':>10} {'-':>10} "
                f"{_fmt(r['gflop_per_update_all_seeds'], '>9.3f')} {'-':>8} {_fmt(r['program_temp_mb'], '>8.1f')}"
            )
            continue
        peak = None if r["peak_bytes_in_use_so_far"] is None else r["peak_bytes_in_use_so_far"] / 2**20
        print(
            f"{r['algo']:5} {r['variant']:7} {r['seeds']:>3} {r['compile_s']:>9.2f} {r['run_s']:>8.3f} "
            f"{r['updates_per_s_per_seed']:>10.1f} {r['updates_per_s_total']:>10.1f} "
            f"{_fmt(r['gflop_per_update_all_seeds'], '>9.3f')} {_fmt(r['tflop_per_s'], '>8.3f')} "
            f"{_fmt(r['program_temp_mb'], '>8.1f')} {_fmt(peak, '>8.1f')} "
            f"{_fmt(r.get('rollout_s_per_1000_updates'), '>9.3f')} {'y' if r['metrics_finite'] else 'NaN!'}"
        )


def main(argv):
    del argv
    for v in FLAGS.variants:
        if v not in ("alone", "cocoa"):
            raise ValueError(f"--variants: unknown {v!r}; expected 'alone' and/or 'cocoa'")
    seeds = [int(s) for s in FLAGS.seeds]
    dev = jax.devices()[0]
    print(
        f"device: {dev.platform} {dev.device_kind}  jax {jax.__version__}  env {FLAGS.env} {DIMS[FLAGS.env]}  "
        f"batch {FLAGS.batch_size}  updates {FLAGS.updates}  precision {FLAGS.precision}  dtype {FLAGS.compute_dtype}  "
        f"anchors {FLAGS.anchor_mode} h={FLAGS.horizon} {FLAGS.anchor_dtype}  tiny={FLAGS.tiny}",
        flush=True,
    )
    rows = []
    for name in FLAGS.algos:
        for variant in FLAGS.variants:
            for s in seeds:
                try:
                    row = bench_one(name, variant, s)
                except Exception as e:  # e.g. out of device memory: record it and go on with the rest
                    rows.append(
                        {"algo": name, "variant": variant, "seeds": s, "error": f"{type(e).__name__}: {e}"[:500]}
                    )
                    print(f"  FAILED {name} {variant} S={s}: {rows[-1]['error'][:200]}", flush=True)
                    continue
                rows.append(row)
                _write(rows, dev)  # after every row: a run stopped at its time limit keeps what it measured
                speed = "" if row.get("compile_only") else f"{row['updates_per_s_total']:.1f} upd/s total, "
                print(f"  done {name} {variant} S={s}: {speed}compile {row['compile_s']:.1f}s", flush=True)
    print()
    print_table(rows)
    if _write(rows, dev):
        print(f"wrote {FLAGS.out}")


def _write(rows, dev) -> bool:
    if not FLAGS.out:
        return False
    meta = {
        "device": f"{dev.platform} {dev.device_kind}",
        "jax": jax.__version__,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "flags": {
            k: FLAGS[k].value
            for k in (
                "algos",
                "variants",
                "seeds",
                "updates",
                "batch_size",
                "env",
                "dataset_size",
                "horizon",
                "anchor_mode",
                "anchor_dtype",
                "precision",
                "compute_dtype",
                "fused_head",
                "fused_head_impl",
                "remat_head",
                "compile_only",
                "unroll",
                "repeats",
                "tiny",
                "task",
                "rollout_length",
            )
        },
    }
    atomic_write_json(FLAGS.out, {"meta": meta, "rows": rows})
    return True


if __name__ == "__main__":
    app.run(main)
