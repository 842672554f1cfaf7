"""CPU XLA flag that cloak-jax sets before jax starts.

On jax 0.10 / jaxlib 0.10 CPU, XLA's fusion emitters make MJX kinematics ~100-600x slower
(one `mjx.kinematics` call on the Franka + Robotiq: 154 ms with them, 0.25 ms without, measured
on this project's 2-core machine). The flag only affects the CPU backend. jaxlib >= 0.11 no
longer knows it and aborts at start-up on an unknown flag (seen with jaxlib 0.11.2 on an H100
machine), so it is added only for jaxlib < 0.11 (read from installed metadata, without importing
jax). It is appended to ``XLA_FLAGS`` once, before jax is first imported; set
``CLOAK_JAX_KEEP_XLA_FLAGS=1`` to leave ``XLA_FLAGS`` exactly as you set it.
"""

from __future__ import annotations

import os
import sys
import warnings
from importlib import metadata

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"


def jaxlib_knows_flag() -> bool:
    """True for the jaxlib versions that accept `CPU_FLAG` (0.10.x and older)."""
    try:
        major, minor = (int(v) for v in metadata.version("jaxlib").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return False
    return (major, minor) < (0, 11)


def set_cpu_xla_flags() -> bool:
    """Append `CPU_FLAG` to XLA_FLAGS if jax has not started yet. Returns True if it is in effect."""
    if os.environ.get("CLOAK_JAX_KEEP_XLA_FLAGS") == "1":
        return CPU_FLAG in os.environ.get("XLA_FLAGS", "")
    flags = os.environ.get("XLA_FLAGS", "")
    if not jaxlib_knows_flag():
        return False
    if "xla_cpu_use_fusion_emitters" in flags:
        return CPU_FLAG in flags
    if "jax" in sys.modules and "jaxlib.xla_client" in sys.modules:
        # XLA reads XLA_FLAGS when the first backend starts; if jax is already imported we may
        # still be in time, but cannot be sure: say so rather than be silently slow.
        warnings.warn(
            "cloak_jax was imported after jax; if a jax backend already started, MJX on CPU runs "
            f"~100x slower. Import cloak_jax first or export XLA_FLAGS={CPU_FLAG}.",
            stacklevel=3,
        )
    os.environ["XLA_FLAGS"] = (flags + " " + CPU_FLAG).strip()
    return True
