"""Process-level XLA settings the CLIs offer as flags (they must be set before JAX starts a backend)."""

from __future__ import annotations

import os

DETERMINISTIC_GPU_FLAG = "--xla_gpu_deterministic_ops=true"


def use_deterministic_gpu_ops() -> str:
    """Make XLA:GPU reductions and scatters run-to-run deterministic; returns the resulting XLA_FLAGS.

    Why: MJX's constraint solver and contact code scatter-add with atomics, so two GPU runs of the same
    seed drift apart from the first physics step (measured: the same walker2d SAC warm-up gave
    train_return 0.108099 and 0.108138, and the actors differed by up to 0.72 after one learning
    chunk). With this flag the two runs' physics-only warm-up chunk matched exactly; it costs speed
    (BENCHMARKS.md). XLA:CPU is deterministic without it.
    """
    return _add_xla_flag(DETERMINISTIC_GPU_FLAG, "use_deterministic_gpu_ops()")


def use_cpu_bf16_fix() -> str:
    """Turn off XLA:CPU's YNNPACK fusions, which miscompile bf16 matmul chains in jax 0.11.2
    (``cocoa_jax.networks.check_compute_dtype_backend``); returns the resulting XLA_FLAGS. A bf16 run needs
    it on a GPU too: the C-MuJoCo evaluator runs the policy on the host's CPU. The GPU backend ignores it."""
    from cocoa_jax.networks import CPU_BF16_XLA_FLAG

    return _add_xla_flag(CPU_BF16_XLA_FLAG, "use_cpu_bf16_fix()")


def _add_xla_flag(flag: str, caller: str) -> str:
    from jax._src import xla_bridge  # jax has no public "is a backend up?" query

    if xla_bridge.backends_are_initialized():
        raise RuntimeError(
            f"{caller} must run before the first JAX computation (XLA reads XLA_FLAGS when it starts a backend)"
        )
    flags = os.environ.get("XLA_FLAGS", "").split()
    if flag not in flags:
        flags.append(flag)
    os.environ["XLA_FLAGS"] = " ".join(flags)
    return os.environ["XLA_FLAGS"]


DEFAULT_COMPILATION_CACHE = "~/.cache/cocoa_jax/xla"


def use_compilation_cache(directory: str | None) -> str | None:
    """Keep compiled XLA programs in ``directory`` (JAX's persistent compilation cache), so a resumed or
    repeated run loads its epoch and evaluation programs instead of compiling them again; None or ""
    leaves it off. Returns the directory used.

    Why: the MJX evaluator alone compiles for ~95 s on a GPU, in every process that evaluates. Programs
    that compile in under a second are not worth a file, and are left out (JAX's default threshold).
    """
    if not directory:
        return None
    import pathlib

    import jax

    path = pathlib.Path(directory).expanduser()
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    return str(path)
