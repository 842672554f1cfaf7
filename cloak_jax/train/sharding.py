"""Data + FSDP sharding of the train state and the input batch (jax.sharding, GSPMD).

Mesh: devices reshaped to [data, fsdp] (axis names "data", "fsdp"); `fsdp` is the config's
`fsdp` field, `data` gets the remaining devices. The batch is split over both axes (every
device gets b / n_devices samples); parameters, optimizer moments and EMA are split over "fsdp"
only (replicated over "data"), so each device holds 1 / fsdp of them and XLA all-gathers a
layer's weights where it is used and reduce-scatters its gradients.

Parameter rule (`param_spec`), the same for every config, read off each leaf's path and shape:
  - leaves under a scanned stack ("blocks" of the ViT, "layers0"/"layers1" of the backbone)
    carry the layer axis first: it is never sharded (scan slices it every iteration);
  - a leaf of >= `min_size` elements is sharded along its LARGEST remaining axis whose length
    the fsdp size divides (ties: the last such axis); otherwise it is replicated.
Optimizer moments mirror the params' tree, so the same rule gives them the same layout.

Multi-host: call `jax.distributed.initialize()` on every process first (README); each process
loads only its own rows of the global batch and `shard_batch` assembles the global array with
`jax.make_array_from_process_local_data`.
"""

from __future__ import annotations

import math

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXES = ("data", "fsdp")
SCANNED = ("blocks", "layers0", "layers1")  # subtrees whose leaves stack the layers on axis 0


def make_mesh(fsdp: int = 1, devices=None) -> Mesh:
    """A [data, fsdp] mesh over `devices` (default: every device of every process)."""
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    if fsdp < 1 or n % fsdp:
        raise ValueError(f"fsdp={fsdp} must divide the number of devices ({n}); e.g. --fsdp {math.gcd(n, 8)}")
    return Mesh(np.asarray(devices).reshape(n // fsdp, fsdp), AXES)


def _path_names(path) -> list[str]:
    out = []
    for k in path:
        for attr in ("key", "name", "idx"):
            if hasattr(k, attr):
                out.append(str(getattr(k, attr)))
                break
    return out


def param_spec(path, shape: tuple[int, ...], fsdp: int, min_size: int = 2**14) -> P:
    """PartitionSpec of one leaf (module docstring)."""
    if fsdp == 1 or math.prod(shape) < min_size:
        return P()
    first = 1 if any(n in SCANNED for n in _path_names(path)) else 0
    best = None
    for ax in range(first, len(shape)):
        if shape[ax] % fsdp == 0 and (best is None or shape[ax] >= shape[best]):
            best = ax
    if best is None:
        return P()
    spec = [None] * len(shape)
    spec[best] = "fsdp"
    return P(*spec)


def state_shardings(abstract_state, mesh: Mesh, min_size: int = 2**14):
    """NamedShardings for every leaf of a (abstract) train state, by `param_spec`."""
    fsdp = mesh.shape["fsdp"]
    return jax.tree_util.tree_map_with_path(
        lambda path, x: NamedSharding(mesh, param_spec(path, tuple(x.shape), fsdp, min_size)), abstract_state)


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over every device."""
    return NamedSharding(mesh, P(AXES))


def shard_batch(batch: dict[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """Global arrays from this process's rows (`jax.make_array_from_process_local_data`).

    Single process: `batch` is the whole global batch. Multi-host: each process passes its own
    b / n_processes rows (in process order) and gets the same global arrays.
    """
    sharding = batch_sharding(mesh)
    n = mesh.devices.size // jax.process_count()  # local devices of the mesh
    out = {}
    for k, v in batch.items():
        if v.shape[0] % n:
            raise ValueError(f"batch[{k!r}] has {v.shape[0]} rows on this process; it must be a multiple of its "
                             f"{n} devices (set batch_size to a multiple of {mesh.devices.size})")
        out[k] = jax.make_array_from_process_local_data(sharding, np.asarray(v))
    return out
