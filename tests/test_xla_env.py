"""The CLIs' --deterministic_gpu switch: sets XLA_FLAGS before a backend starts, refuses afterwards."""

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import os
    from experiments.xla_env import DETERMINISTIC_GPU_FLAG, use_deterministic_gpu_ops
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    flags = use_deterministic_gpu_ops()
    assert flags.split() == ["--xla_force_host_platform_device_count=2", DETERMINISTIC_GPU_FLAG], flags
    assert use_deterministic_gpu_ops() == flags  # idempotent
    import jax
    assert jax.device_count() == 2  # the flags reached the backend XLA then started
    try:
        use_deterministic_gpu_ops()
    except RuntimeError as e:
        assert "before the first JAX computation" in str(e)
        print("XLA_ENV_OK")
""")


def test_deterministic_gpu_flag_reaches_xla_and_refuses_late_calls():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT], env=env, cwd=root, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0 and "XLA_ENV_OK" in proc.stdout, proc.stdout[-2000:] + proc.stderr[-2000:]


BF16_SCRIPT = textwrap.dedent("""
    import dataclasses, os
    import numpy as np
    from absl import flags
    from experiments import train as train_cli
    from cocoa_jax import networks as N
    flags.FLAGS(["train", "--workdir=unused", "--compute_dtype=bfloat16"])
    train_cli.set_up_process()
    assert N.CPU_BF16_XLA_FLAG in os.environ["XLA_FLAGS"].split(), os.environ["XLA_FLAGS"]
    import jax
    net = dataclasses.replace(N.network_defaults("iql", True), compute_dtype="bfloat16")
    actor = N.make_actor(net, 3, "tanh_gaussian", 1.0)
    obs, anchor = jax.random.normal(jax.random.key(0), (2, 64, 11))
    N.check_compute_dtype_backend = lambda *a, **k: None  # what the evaluator's host policy got on a GPU machine
    params = actor.init(jax.random.key(1), obs, anchor=anchor)
    out = jax.jit(lambda p: actor.apply(p, obs, anchor=anchor))(params)
    print("FINITE" if all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(out)) else "NOT FINITE")
""")


def test_a_bf16_run_turns_off_the_cpu_fusions_that_break_its_policy():
    """--compute_dtype=bfloat16 adds XLA:CPU's fix to XLA_FLAGS, and a bilinear bf16 actor on the CPU then gives
    finite actions (without the fix, in jax 0.11.2, NaN: what the C-MuJoCo evaluator's host policy produced in a
    GPU run)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    proc = subprocess.run(
        [sys.executable, "-c", BF16_SCRIPT], env=env, cwd=root, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().splitlines()[-1] == "FINITE", proc.stdout[-500:]
