"""Suite-wide setup: a persistent XLA compilation cache for the run.

The suite is mostly compiles of tiny programs, and many tests call ``train()`` several times with the
same configuration (kill/resume, straight vs resumed), which rebuilds and recompiles the same
programs. A cache shared within the run compiles each of them once (tests/test_train.py: 196 s ->
163 s on the 2-core CPU). Cached executables are the compiled programs themselves, so results do not
change. A user's own ``JAX_COMPILATION_CACHE_DIR`` is left as it is.
"""

import os
import shutil
import tempfile

_cache_dir = None


def pytest_configure(config):
    global _cache_dir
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
