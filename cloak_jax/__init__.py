"""cloak-jax: Cloak (masking the end-effector from a VLA's wrist camera) in JAX.

Importing the package sets a CPU XLA flag before jax starts (see `cloak_jax._xla_flags`).
"""

from cloak_jax._xla_flags import set_cpu_xla_flags as _set_cpu_xla_flags

_set_cpu_xla_flags()

__version__ = "0.1.0"
