"""Test setup: CPU backend and the CPU XLA flag, set before jax is imported anywhere."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import cloak_jax  # noqa: E402,F401  (sets XLA_FLAGS before jax starts)
