"""cocoa_jax: offline RL (BC, CQL, IQL, MOPO, MOBILE, each alone or +COCOA) in JAX, vmapped over seeds."""

__version__ = "0.1.0"
