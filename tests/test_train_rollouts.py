"""The trainer's model-rollout path and its compile count, on a toy algorithm with a rollout hook.

The toy is BC with a ``make_collect``: every 5 updates it "rolls out" 8 rows from dataset states with the
current actor (rewards 100 mark them as model rows; a random quarter is dropped, as terminated rows
are), into a per-seed ring of 20 rows that wraps within the run. Batches are 25 % dataset rows.
"""

import contextlib
import dataclasses
import logging
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cocoa_jax import algos, data
from cocoa_jax.algos import bc
from cocoa_jax.networks import NetConfig
from cocoa_jax.run_io import CheckpointStore
from cocoa_jax.train import TrainConfig, train
from cocoa_jax.train.models import run_algorithm
from tests.helpers import log_rows, write_tiny_hopper

EVERY, ROWS, CAPACITY, REAL_RATIO = 5, 8, 20, 0.25
TRACES = {"update": 0, "rollout": 0}


def _make_update(config, act_dim):
    inner = bc.make_update(config, act_dim)

    def update(state, batch, key):
        TRACES["update"] += 1  # Python runs this only while tracing
        state, m = inner(state, batch, key)
        return state, {**m, "model_share": jnp.mean(batch.rewards >= 100.0)}

    return update


def _make_collect(config, obs_dim, act_dim, anchor_fn):
    act = bc.make_act(config, act_dim, anchor_fn)

    def rollout(state, dataset, key):
        TRACES["rollout"] += 1
        k_idx, k_keep = jax.random.split(key)
        obs = dataset.observations[data.uniform_rows(k_idx, dataset.observations.shape[0], ROWS)]
        a = act(bc.policy_params(state), obs)
        rows = data.Batch(obs, a, jnp.full((ROWS,), 100.0), obs + 0.1 * a.sum(-1, keepdims=True), jnp.zeros(ROWS))
        return rows, jax.random.bernoulli(k_keep, 0.75, (ROWS,))

    return algos.ModelRollouts(
        every=EVERY,
        capacity=CAPACITY,
        real_ratio=REAL_RATIO,
        rollout=rollout,
        policy=lambda state: state.actor.params,
        with_policy=lambda state, params: state.replace(actor=state.actor.replace(params=params)),
    )


TOY = types.SimpleNamespace(
    RUN_DEFAULTS=algos.RunDefaults(epochs=4, eval_episodes=2),
    init=bc.init,
    make_update=_make_update,
    make_act=bc.make_act,
    policy_params=bc.policy_params,
    make_collect=_make_collect,
)


@pytest.fixture(scope="module", autouse=True)
def toy_registered():
    """The toy is registered for this module's tests only (others check the registry's contents)."""
    from cocoa_jax.algos import registry

    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(registry._MODULES, "toy_rollouts", TOY)
        mp.setitem(registry.CONFIGS, "toy_rollouts", algos.BCConfig)
        yield


def test_register_checks_the_module():
    with pytest.raises(ValueError, match=r"lacks \['make_update'\]"):
        algos.register(
            "broken",
            types.SimpleNamespace(**{k: v for k, v in vars(TOY).items() if k != "make_update"}),
            algos.BCConfig,
        )
    with pytest.raises(ValueError, match="AlgoConfig subclass"):
        algos.register("broken", TOY, dict)
    assert "broken" not in algos.registered() and "toy_rollouts" in algos.registered()


@pytest.fixture(scope="module")
def hopper_file(tmp_path_factory):
    return write_tiny_hopper(tmp_path_factory.mktemp("data") / "hopper_medium-v2.hdf5")


def _cfg(path, **kw):
    base = dict(
        algo="toy_rollouts",
        task="hopper-medium-v2",
        num_seeds=2,
        epochs=4,
        steps_per_epoch=10,
        batch_size=16,
        eval_every=2,
        last_k=1,
        checkpoint_every=1,
        eval_backend="cpu",
        dataset=str(path),
        algo_overrides=(("lr", 1e-3), ("net", NetConfig(hidden_dims=(16, 16)))),
    )
    base.update(kw)
    return TrainConfig(**base)


def _final(cfg, workdir):
    """The last checkpoint's states and model buffer, restored with the trainer's own layout."""
    algo = run_algorithm(cfg.algo, 11, 3, cfg.algo_config())
    states = jax.eval_shape(jax.vmap(algo.init), jax.random.split(jax.random.key(0), cfg.num_seeds))
    one = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), states)
    rows, _ = jax.eval_shape(
        algo.collect.rollout,
        one,
        data.Batch(*(jax.ShapeDtypeStruct((600,) + s, jnp.float32) for s in ((11,), (3,), (), (11,), ()))),
        jax.random.key(0),
    )
    ring = data.ring_init(jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), rows), CAPACITY)
    ring = jax.tree.map(lambda x: jax.ShapeDtypeStruct((cfg.num_seeds,) + x.shape, x.dtype), ring)
    actor = jax.eval_shape(lambda s: algo.policy_params(s).actor, states)

    def shapes(meta):
        stack = lambda n: jax.tree.map(lambda x: jax.ShapeDtypeStruct((n,) + x.shape, x.dtype), actor)
        taken = min(cfg.last_k, max(0, meta["epoch"] - (cfg.epochs - cfg.last_k)))
        return {"states": states, "buffer": ring, "snapshots": stack(taken), "curve": stack(len(meta["pending_evals"]))}

    tree, meta = CheckpointStore(workdir / "checkpoints").restore_latest(shapes)
    return tree, meta


def test_rollout_buffer_resumes_identically_and_mixes_batches(hopper_file, tmp_path):
    cfg = _cfg(hopper_file)
    straight = train(cfg, tmp_path / "straight", progress=False)
    train(cfg, tmp_path / "resumed", progress=False, stop_after=3)
    part, meta = _final(cfg, tmp_path / "resumed")
    assert meta["epoch"] == 3
    buf = part["buffer"]
    # 6 rollouts of 8 rows, a quarter dropped: more rows than the ring holds, so it has wrapped.
    kept = np.asarray(buf.size)
    assert np.all(kept == CAPACITY) and np.all(np.asarray(buf.data.rewards) == 100.0)
    resumed = train(cfg, tmp_path / "resumed", progress=False)
    assert log_rows(tmp_path / "resumed") == log_rows(tmp_path / "straight")
    assert resumed["last_k_score_per_seed"] == straight["last_k_score_per_seed"]
    a, _ = _final(cfg, tmp_path / "straight")
    b, _ = _final(cfg, tmp_path / "resumed")
    jax.tree.map(np.testing.assert_array_equal, a, b)  # agent states and model buffers, bitwise
    # Each batch: int(16 · 0.25) = 4 dataset rows, then 12 model rows.
    for row in log_rows(tmp_path / "straight"):
        np.testing.assert_allclose(row["metrics"]["model_share"], [12 / 16] * 2, rtol=1e-6)
        assert row["metrics"]["model_rows"][0] <= CAPACITY
        # every stored toy row has reward 100; a rollout keeps some of its 8 rows (mean over 2 periods)
        np.testing.assert_allclose(row["metrics"]["rollout_reward_mean"], [100.0] * 2, rtol=1e-6)
        assert all(0 < k <= ROWS for k in row["metrics"]["rollout_rows"])
    assert log_rows(tmp_path / "straight")[-1]["metrics"]["model_rows"] == [CAPACITY] * 2


@pytest.mark.parametrize("stop", [1, 3])
def test_a_model_buffer_checkpointed_as_its_rollouts_resumes_identically(hopper_file, tmp_path, stop):
    """model_buffer_checkpoint="replay": the checkpoint holds the record of the last rollouts, not the
    rows; the resumed run rebuilds the ring by running them again and ends bitwise where the straight run
    (rows in its checkpoints) does. Epoch 1 (2 rollouts, ~12 rows of 20): rebuilt from the start; epoch 3
    (6 rollouts): from the newest rollouts that rewrite every slot, the ring having wrapped."""
    straight = train(_cfg(hopper_file), tmp_path / "straight", progress=False)
    cfg = _cfg(hopper_file, model_buffer_checkpoint="replay")
    train(cfg, tmp_path / "replay", progress=False, stop_after=stop)
    meta = CheckpointStore(tmp_path / "replay" / "checkpoints").latest_meta()
    assert meta["epoch"] == stop and meta["model_buffer"]["format"] == "replay"
    saved = (tmp_path / "replay" / "checkpoints" / "steps" / str(stop) / "tree" / "_METADATA").read_text()
    assert "rollouts" in saved and "buffer" not in saved  # the record, not the rows
    resumed = train(cfg, tmp_path / "replay", progress=False)
    assert log_rows(tmp_path / "replay") == log_rows(tmp_path / "straight")
    assert resumed["last_k_score_per_seed"] == straight["last_k_score_per_seed"]
    assert "inexact_resumes" not in resumed


def test_replay_starts_by_hand():
    """The first rollout to run again: the newest from which the kept rows fill the ring (20 rows), or the
    oldest when the ring was empty before it; None when neither holds."""
    from cocoa_jax.train import model_buffer

    def record(counts, k=3):
        rec = model_buffer.init_record({"w": jnp.zeros(2)}, jax.random.key(0), k)
        ring = data.ring_init({"x": jnp.zeros(())}, CAPACITY)
        for c in counts:
            rec = model_buffer.record_rollout(rec, {"w": jnp.ones(2)}, jax.random.key(c), ring, jnp.int32(c))
            ring = data.ring_push(ring, {"x": jnp.ones(c)})
        return jax.tree.map(lambda x: x[None], rec)  # one seed

    starts = lambda counts, k=3: model_buffer.replay_starts(record(counts, k), CAPACITY)  # noqa: E731
    assert starts([3, 4]).tolist() == [0]  # 7 rows since the start
    assert starts([8, 6, 7, 5, 9]).tolist() == [0]  # the logged 7 + 5 + 9 = 21 rewrite every slot
    assert starts([8, 6, 7, 5, 9], k=5).tolist() == [2]  # 7 + 5 + 9: the newest start that covers
    assert starts([8, 6, 7, 5, 9, 4]) is None  # logged 5 + 9 + 4 = 18 < 20, and the ring was not empty


def test_a_record_too_short_for_the_ring_checkpoints_the_rows(hopper_file, tmp_path):
    """With room for 2 rollouts (~12 rows) the record cannot rebuild a wrapped ring of 20: those
    checkpoints hold the rows, and the run still resumes to the straight run's numbers."""
    straight = train(_cfg(hopper_file), tmp_path / "straight", progress=False)
    cfg = _cfg(hopper_file, model_buffer_checkpoint="replay", replay_rollouts=2)
    train(cfg, tmp_path / "short", progress=False, stop_after=3)
    assert CheckpointStore(tmp_path / "short" / "checkpoints").latest_meta()["model_buffer"]["format"] == "rows"
    resumed = train(cfg, tmp_path / "short", progress=False)
    assert log_rows(tmp_path / "short") == log_rows(tmp_path / "straight")
    assert resumed["last_k_score_per_seed"] == straight["last_k_score_per_seed"]


@contextlib.contextmanager
def _captured(logger_name: str):
    """The log records of ``logger_name`` (and below) while the block runs."""
    records = []
    handler = logging.Handler(logging.DEBUG)
    handler.emit = records.append
    logger = logging.getLogger(logger_name)
    old_level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG)
    try:
        yield records
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old_level)


def test_the_epoch_compiles_once_per_run(hopper_file, tmp_path):
    cfg = _cfg(hopper_file, algo_overrides=(("lr", 2e-3), ("net", NetConfig(hidden_dims=(16, 16)))))  # uncached
    before = dict(TRACES)
    with jax.log_compiles(True), _captured("jax") as first:
        train(cfg, tmp_path / "run", progress=False, stop_after=1)
    assert any("one_seed" in r.getMessage() for r in first)  # the log does show the epoch compiling
    after_first = dict(TRACES)
    # One trace of the compiled epoch: the update twice (the metrics' shapes, then the scan body), the
    # rollout twice (the model buffer's row shapes, then the period scan).
    assert {k: after_first[k] - before[k] for k in TRACES} == {"update": 2, "rollout": 2}
    with jax.log_compiles(True), _captured("jax") as records:
        train(cfg, tmp_path / "run", progress=False)  # epochs 2-4, resumed in the same process
    assert TRACES == after_first  # no retrace, neither of the update nor of the rollout
    # ... and no recompile of the epoch: the restored carry is placed as a fresh one is (a program's input
    # placement is part of it, and of its persistent-cache key).
    compiled = [r.getMessage() for r in records if "one_seed" in r.getMessage()]
    assert compiled == [], compiled


def test_rollout_period_must_divide_the_epoch(hopper_file, tmp_path):
    with pytest.raises(ValueError, match="multiple of the algorithm's rollout period"):
        train(_cfg(hopper_file, steps_per_epoch=7), tmp_path / "bad", progress=False)


def test_matmul_precision_applies_to_the_epochs_and_their_replay_only(hopper_file, tmp_path, monkeypatch):
    """TrainConfig.matmul_precision: the updates and rollouts compile under it, also the rollouts a resume
    runs again; the evaluation's policy compiles under the default (as the models' fit does: outside the
    epochs). Seen as the precision each function is traced with."""
    seen = {"update": set(), "rollout": set(), "act": set()}
    now = lambda: jax.config.jax_default_matmul_precision  # noqa: E731

    def make_update(config, act_dim):
        inner = _make_update(config, act_dim)
        return lambda state, batch, key: (seen["update"].add(now()), inner(state, batch, key))[1]

    def make_collect(config, obs_dim, act_dim, anchor_fn):
        inner = _make_collect(config, obs_dim, act_dim, anchor_fn)
        traced = lambda state, dataset, key: (seen["rollout"].add(now()), inner.rollout(state, dataset, key))[1]  # noqa: E731
        return dataclasses.replace(inner, rollout=traced)

    def make_act(config, act_dim, anchor_fn=None):
        inner = bc.make_act(config, act_dim, anchor_fn)
        return lambda params, obs, *a: (seen["act"].add(now()), inner(params, obs, *a))[1]

    monkeypatch.setattr(TOY, "make_update", make_update)
    monkeypatch.setattr(TOY, "make_collect", make_collect)
    monkeypatch.setattr(TOY, "make_act", make_act)
    cfg = _cfg(hopper_file, matmul_precision="bfloat16", model_buffer_checkpoint="replay", eval_every=1)
    run_algorithm.cache_clear()  # the module's other tests built the toy, with its own functions, for this config
    try:
        train(cfg, tmp_path / "run", progress=False, stop_after=2)
        seen["rollout"].clear()
        train(cfg, tmp_path / "run", progress=False)  # resumes: the record's rollouts run again first
    finally:
        run_algorithm.cache_clear()  # the wrapped toy stays out of later tests
    assert seen["update"] == {"bfloat16"} and seen["rollout"] == {"bfloat16"}
    assert None in seen["act"]  # the evaluation's policy (the rollouts' own act runs under bfloat16)
    with pytest.raises(ValueError, match="matmul_precision='half'"):
        _cfg(hopper_file, matmul_precision="half")
