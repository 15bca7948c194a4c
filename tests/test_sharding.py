"""Seed axis sharded over 4 (simulated CPU) devices gives the per-seed results of the unsharded run,
and its checkpoints restore in a process with one device."""

import os
import subprocess
import sys
import textwrap

import jax
import numpy as np

from cocoa_jax.networks import NetConfig
from cocoa_jax.train import TrainConfig
from tests.helpers import final_states, write_tiny_hopper

SCRIPT = textwrap.dedent("""
    import sys
    import jax, numpy as np
    from cocoa_jax.networks import NetConfig
    from cocoa_jax.train import TrainConfig, train
    from tests.helpers import final_states

    assert len(jax.devices()) == 4, jax.devices()
    from cocoa_jax.sharding import seed_sharding
    placed = seed_sharding(4).seeds(jax.numpy.arange(8.0).reshape(4, 2))
    out = jax.jit(jax.vmap(lambda v: v * 2))(placed)  # a vmapped program keeps the seed partition
    assert len(placed.sharding.device_set) == 4 and len(out.sharding.device_set) == 4
    assert seed_sharding(6).num_devices == 2 and seed_sharding(1).num_devices == 1
    path, out = sys.argv[1], sys.argv[2]
    results = {}
    for shard in (True, False):
        cfg = TrainConfig(algo="bc", task="hopper-medium-v2", num_seeds=4, epochs=2, steps_per_epoch=5,
                          batch_size=16, eval_every=100, last_k=1, eval_episodes=1, eval_backend="cpu",
                          dataset=path, shard_seeds=shard,
                          algo_overrides=(("net", NetConfig(hidden_dims=(16, 16))),))
        train(cfg, f"{out}/shard{int(shard)}", progress=False)
        results[shard], _ = final_states(cfg, __import__("pathlib").Path(f"{out}/shard{int(shard)}"))
    import json
    cfg_rec = json.load(open(f"{out}/shard1/config.json"))
    assert cfg_rec["seed_devices"] == 4, cfg_rec["seed_devices"]
    assert json.load(open(f"{out}/shard0/config.json"))["seed_devices"] == 1
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-6), results[True], results[False])
    # cells as lanes: two learning rates x 2 seeds = 4 lanes over the 4 devices
    import dataclasses
    from cocoa_jax.train.config import LaneCell
    over = (("net", NetConfig(hidden_dims=(16, 16))),)
    lanes = {}
    for shard in (True, False):
        cfg = TrainConfig(algo="bc", task="hopper-medium-v2", num_seeds=2, epochs=2, steps_per_epoch=5,
                          batch_size=16, eval_every=100, last_k=1, eval_episodes=1, eval_backend="cpu",
                          dataset=path, shard_seeds=shard, algo_overrides=over,
                          cells=(LaneCell("hopper-medium-v2", over),
                                 LaneCell("hopper-medium-v2", over + (("lr", 1e-3),))))
        train(cfg, f"{out}/lanes{int(shard)}", progress=False)
        lanes_cfg = dataclasses.replace(cfg.cell_config(0), num_seeds=4)
        lanes[shard], _ = final_states(lanes_cfg, __import__("pathlib").Path(f"{out}/lanes{int(shard)}"))
    assert json.load(open(f"{out}/lanes1/config.json"))["seed_devices"] == 4
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-6), lanes[True], lanes[False])
    print("SHARDED_OK")
""")


def test_sharded_seeds_equal_unsharded(tmp_path):
    path = write_tiny_hopper(tmp_path / "hopper_medium-v2.hdf5")
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip(),
    )
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(path), str(tmp_path)],
        env=env,
        cwd=root,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0 and "SHARDED_OK" in proc.stdout, proc.stdout[-3000:] + proc.stderr[-3000:]

    # This process has one device, as has a CPU machine that picks up a run saved on GPUs: the
    # checkpoint's recorded devices (cpu:0-3 here, cuda:0 there) must not be needed to restore it.
    assert len(jax.devices()) == 1, jax.devices()
    cfg = TrainConfig(
        algo="bc",
        task="hopper-medium-v2",
        num_seeds=4,
        epochs=2,
        steps_per_epoch=5,
        batch_size=16,
        last_k=1,
        algo_overrides=(("net", NetConfig(hidden_dims=(16, 16))),),
    )
    sharded, meta = final_states(cfg, tmp_path / "shard1")
    unsharded, _ = final_states(cfg, tmp_path / "shard0")
    assert meta["epoch"] == 2
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-6), sharded, unsharded)
