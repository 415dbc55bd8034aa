"""Device mesh and the sharding rules of params, optimizer state and batches — all in one place.

Mesh axes: ("data", "fsdp"). Params and Adam moments are sharded over "fsdp" (ZeRO-3 / FSDP style: each
device holds 1/fsdp of every large tensor; XLA all-gathers a layer's weights where they are used);
batches are split along their leading axis over BOTH axes, so every device works on different
sequences (data × fsdp shards of the batch).

Param rule (`param_spec`): the first of PARAM_RULES whose regex matches the "/"-joined path and whose
chosen dim is divisible by the fsdp size; otherwise the LARGEST dim divisible by it; tensors below
`MIN_SHARD_ELEMENTS` (norm scales, biases) and those with no divisible dim are replicated. Optimizer
leaves take the spec of the param whose path their own path ends with (optax nests param trees inside
its state), other leaves (counts) are replicated.

Multi-host: `maybe_initialize_distributed(mode)` calls `jax.distributed.initialize()` when mode is "on",
or "auto" and a coordinator is configured in the environment (JAX_COORDINATOR_ADDRESS, or a SLURM /
Open MPI launch with more than one process); JAX_NUM_PROCESSES / JAX_PROCESS_ID (set by
`navimaster_jax.launch`, or by hand on each host) give the process count and rank, and
NAVIMASTER_CPU_COLLECTIVES=gloo the CPU backend's cross-process collectives.
"""

from __future__ import annotations

import re
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from navimaster_jax.runtime import initialize_distributed
from navimaster_jax.train.config import MeshConfig
from navimaster_jax.train.state import path_str

DATA, FSDP = "data", "fsdp"
BATCH_AXES = (DATA, FSDP)
#: (path regex, dim to shard over fsdp). The vocabulary axis of the embedding and head is the largest
#: and splits evenly for Qwen's 152064 ids; LoRA adapters (A (in, r), B (r, out), models/lora.py) split
#: their layer's side, never the rank; other tensors fall back to the largest divisible dim.
PARAM_RULES: tuple[tuple[str, int], ...] = (
    (r"embed_tokens$", 0),
    (r"lm_head/kernel$", 1),
    (r"/lora/a$", 0),
    (r"/lora/b$", 1),
)
MIN_SHARD_ELEMENTS = 2**14


def maybe_initialize_distributed(mode: str) -> bool:
    """Initialises jax.distributed for a multi-host launch (`runtime.initialize_distributed`, which entry
    points call first, before anything starts the XLA backend).

    Args:
      mode: "on" (always), "off" (never) or "auto" (when the environment names a coordinator or a
        multi-process SLURM / Open MPI job).

    Returns:
      True if jax.distributed is initialised (now or earlier).
    """
    return initialize_distributed(mode)


def make_mesh(config: MeshConfig, devices: list | None = None) -> Mesh:
    """A (data, fsdp) mesh over all (or the given) devices.

    Args:
      config: mesh block; data = None takes every device left after fsdp.
      devices: defaults to jax.devices().

    Returns:
      Mesh with axis names ("data", "fsdp").

    Raises:
      ValueError: the sizes do not multiply to the device count (fields named).
    """
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    fsdp = config.fsdp
    if n % fsdp:
        raise ValueError(f"config.mesh.fsdp={fsdp} does not divide the {n} devices")
    data = n // fsdp if config.data is None else config.data
    if data * fsdp != n:
        raise ValueError(f"config.mesh.data × config.mesh.fsdp = {data}×{fsdp} ≠ {n} devices")
    return Mesh(np.asarray(devices).reshape(data, fsdp), (DATA, FSDP))


def param_spec(path: str, shape: tuple[int, ...], fsdp: int) -> PartitionSpec:
    """The PartitionSpec of one parameter (module docstring rule)."""
    if fsdp == 1 or int(np.prod(shape, dtype=np.int64)) < MIN_SHARD_ELEMENTS:
        return PartitionSpec()
    dim = None
    for pattern, d in PARAM_RULES:
        if re.search(pattern, path) and d < len(shape) and shape[d] % fsdp == 0:
            dim = d
            break
    if dim is None:
        order = sorted(range(len(shape)), key=lambda i: (-shape[i], i))
        dim = next((i for i in order if shape[i] % fsdp == 0), None)
    if dim is None:
        return PartitionSpec()
    return PartitionSpec(*[FSDP if i == dim else None for i in range(len(shape))])


def param_shardings(params: Any, mesh: Mesh) -> Any:
    """NamedSharding pytree for params (arrays or ShapeDtypeStructs)."""
    fsdp = mesh.shape[FSDP]
    return jax.tree_util.tree_map_with_path(
        lambda p, x: NamedSharding(mesh, param_spec(path_str(p), tuple(x.shape), fsdp)), params
    )


def tree_shardings(tree: Any, params: Any, mesh: Mesh) -> Any:
    """Shardings of a pytree holding param-shaped subtrees (optimizer state): matched by path suffix."""
    fsdp = mesh.shape[FSDP]
    specs = {}
    for p, x in jax.tree_util.tree_flatten_with_path(params)[0]:
        specs[path_str(p)] = param_spec(path_str(p), tuple(x.shape), fsdp)

    def one(path, leaf):
        s = path_str(path)
        for name, spec in specs.items():
            if (s == name or s.endswith("/" + name)) and len(spec) <= len(getattr(leaf, "shape", ())):
                return NamedSharding(mesh, spec)
        return NamedSharding(mesh, PartitionSpec())

    return jax.tree_util.tree_map_with_path(one, tree)


def state_shardings(state: Any, mesh: Mesh) -> Any:
    """Shardings of a TrainState (params and opt_state by the rules; step and rng replicated)."""
    rep = NamedSharding(mesh, PartitionSpec())
    return type(state)(
        step=rep,
        params=param_shardings(state.params, mesh),
        opt_state=tree_shardings(state.opt_state, state.params, mesh),
        rng=rep,
    )


def batch_sharding(mesh: Mesh, ndim: int, axis: int = 0) -> NamedSharding:
    """Split `axis` of an ndim array over every device (data × fsdp), replicate the rest."""
    spec = [None] * ndim
    spec[axis] = BATCH_AXES
    return NamedSharding(mesh, PartitionSpec(*spec))


def replicated(mesh: Mesh) -> NamedSharding:
    """The fully replicated sharding."""
    return NamedSharding(mesh, PartitionSpec())


def put_global(x: Any, sharding: NamedSharding) -> jax.Array:
    """A host array that every process holds whole (the same batch: the data schedule is seeded) as a
    global jax.Array: each process transfers only the shards its own devices hold
    (`jax.make_array_from_callback`), so on several hosts no host ships another host's part of the batch.
    On one host it is a plain sharded device_put. A global jax.Array spanning several processes (built from
    process-local rows, train/local_rows.py) is already placed: it is returned as it is."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        if not x.sharding.is_equivalent_to(sharding, x.ndim):
            raise ValueError(f"a global array laid out as {x.sharding}, asked for {sharding}")
        return x
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])


def put_tree(tree: Any, shardings: Any) -> Any:
    """A pytree (params, train state) onto its shardings: device_put in one process; with several,
    put_global per leaf (device_put cannot target other hosts' devices from a local array)."""
    if jax.process_count() == 1:
        return jax.device_put(tree, shardings)
    return jax.tree.map(put_global, tree, shardings)


def place_batch(mesh: Mesh, x: Any, axis: int = 0) -> jax.Array:
    """put_global of a batch array split over data × fsdp along `axis`."""
    return put_global(x, batch_sharding(mesh, np.ndim(x), axis))


def num_batch_shards(mesh: Mesh) -> int:
    """How many ways the batch's leading axis is split (data × fsdp)."""
    return mesh.shape[DATA] * mesh.shape[FSDP]
