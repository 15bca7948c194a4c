"""Suite-wide setup: cheaper XLA:CPU compiles and a persistent compilation cache for the run.

The suite is mostly compiles of tiny programs, and many tests call ``train()`` several times with the
same configuration (kill/resume, straight vs resumed), which rebuilds and recompiles the same
programs. A cache shared within the run compiles each of them once (tests/test_train.py: 196 s ->
163 s on the 2-core CPU). Cached executables are the compiled programs themselves, so results do not
change. A user's own ``JAX_COMPILATION_CACHE_DIR`` is left as it is.

The programs also compile at LLVM optimisation level 0 (XLA_FLAGS, read when the backend starts):
the suite's tiny networks and short loops spend far longer compiling than running, and level 0
compiles them in about half the time while running them a few times slower (tests/test_train.py:
160 s -> 90 s; the whole suite on 2 cores: 547 s -> 386 s). XLA's own graph passes still run, so
the programs compute the same functions; the tests' tolerances cover the rounding differences.
``COCOA_JAX_TEST_XLA_OPT=1`` keeps XLA's default level, to check a failure against it.
"""

import os
import shutil
import tempfile

_cache_dir = None
FAST_COMPILE_FLAGS = ("--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true")


def _add_fast_compile_flags():
    if os.environ.get("COCOA_JAX_TEST_XLA_OPT") == "1":
        return
    flags = os.environ.get("XLA_FLAGS", "").split()
    names = {f.split("=")[0] for f in flags}
    # A user's own setting of either flag wins; subprocesses of the tests inherit the result.
    flags += [f for f in FAST_COMPILE_FLAGS if f.split("=")[0] not in names]
    os.environ["XLA_FLAGS"] = " ".join(flags)


def pytest_configure(config):
    global _cache_dir
    _add_fast_compile_flags()
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    import jax

    _cache_dir = tempfile.mkdtemp(prefix="cocoa_jax_xla_cache_")  # one per process (xdist worker)
    jax.config.update("jax_compilation_cache_dir", _cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_unconfigure(config):
    if _cache_dir is not None:
        shutil.rmtree(_cache_dir, ignore_errors=True)
