"""The JAX interfaces that moved between the oldest JAX that pyproject.toml allows and today's, each looked up
once, at import: the code calls the names defined here and never asks for a version while tracing."""

from __future__ import annotations

import jax

__all__ = ["enable_x64"]

# A context manager that turns float64 on or off inside its block: `jax.enable_x64` from JAX 0.8.0,
# `jax.experimental.enable_x64` before (removed since).
enable_x64 = getattr(jax, "enable_x64", None)
if enable_x64 is None:
    from jax.experimental import enable_x64
