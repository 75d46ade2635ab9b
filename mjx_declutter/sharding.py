"""Data parallelism over a device mesh with JAX's own SPMD partitioner and distributed runtime (docs/sharding.md).

One 1-D ``jax.sharding.Mesh`` with the axis ``data`` spans ``jax.devices()``, every local device of every process.
The learner is written for the global batch. Sharding annotations say how its arrays are split:

- along ``data`` (axis 0): the envs of a rollout (env state, actions, episodes), the replay buffer's episode
  arrays and each update's minibatch;
- replicated: params, target params, optimiser states, normalisers, keys, counters and the buffer's small
  ``valid`` / ``insert_at`` bookkeeping.

``jax.jit`` partitions the one program, so that the batch means in the losses become cross-device sums (gradients
averaged over the global minibatch), the normaliser sums over all envs become cross-device sums (statistics
combined across devices), and a one-device mesh is the unsharded program of before. Nothing here is traced
differently per device count except ``replay.Layout``, which keeps each device's inserts in its own buffer block.

Multi-host: ``initialize()`` starts ``jax.distributed`` when the process was launched as one of several (the
JAX_* variables below, or SLURM / Open MPI, which JAX detects itself). All processes run the same program;
only ``is_main()`` writes logs, while orbax checkpoints are written by all of them together (each its shards).
"""
from __future__ import annotations

import os
from typing import Any, Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

AXIS = "data"  # the mesh axis envs, replay episodes and minibatches are split along


def initialize() -> bool:
    """Start ``jax.distributed`` when launched as one of several processes; True if it did. Call before any
    other JAX use.

    Explicit launch: JAX_COORDINATOR_ADDRESS=host:port, JAX_NUM_PROCESSES=N and JAX_PROCESS_ID=i in each process.
    Under SLURM (SLURM_NTASKS > 1) or Open MPI (OMPI_COMM_WORLD_SIZE > 1) JAX reads its cluster's variables itself.
    """
    num = os.environ.get("JAX_NUM_PROCESSES")
    if num is not None and int(num) > 1:
        missing = [v for v in ("JAX_COORDINATOR_ADDRESS", "JAX_PROCESS_ID") if v not in os.environ]
        if missing:
            raise ValueError(f"JAX_NUM_PROCESSES={num} also needs {' and '.join(missing)} in the environment")
        jax.distributed.initialize(coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
                                   num_processes=int(num), process_id=int(os.environ["JAX_PROCESS_ID"]))
        return True
    if int(os.environ.get("SLURM_NTASKS", "1")) > 1 or int(os.environ.get("OMPI_COMM_WORLD_SIZE", "1")) > 1:
        jax.distributed.initialize()
        return True
    return False


def make_mesh(devices: Optional[Sequence[jax.Device]] = None) -> Mesh:
    """The 1-D data mesh over ``devices`` (default: all devices of all processes)."""
    return Mesh(np.asarray(jax.devices() if devices is None else list(devices)), (AXIS,))


def check_divisible(num_envs: int, batch_size: int, n_devices: int) -> None:
    """Raise a one-line ValueError unless the global env count and minibatch split evenly over the devices."""
    for flag, value in (("num-envs", num_envs), ("batch-size", batch_size)):
        if value % n_devices:
            raise ValueError(f"--{flag} {value} must be divisible by the device count {n_devices} "
                             "(it counts all devices together)")


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def along(mesh: Mesh, axis: int = 0) -> NamedSharding:
    """Axis ``axis`` (0: envs, episodes, rows; 1 behind a leading run axis) split over the data axis."""
    return NamedSharding(mesh, P(*(None,) * axis, AXIS))


def constrain(tree: Any, mesh: Mesh) -> Any:
    """Inside jit: split axis 0 of every leaf over the devices (envs, episodes, minibatch rows)."""
    return jax.lax.with_sharding_constraint(tree, jax.tree.map(lambda _: along(mesh), tree))


def state_shardings(state: Any, mesh: Mesh, split: Any, axis: int = 0) -> Any:
    """Shardings for a pytree: ``along(mesh, axis)`` for the leaves of the subtree ``split(state)``, ``replicated``
    else (``axis`` 1 for the states of many runs, whose axis 0 is the run).

    ``split`` picks the subtree, e.g. ``lambda ts: ts.replay.episodes``; leaves are matched by identity, so
    ``state`` may hold arrays or ShapeDtypeStructs.
    """
    sharded = {id(x) for x in jax.tree.leaves(split(state))}
    return jax.tree.map(lambda x: along(mesh, axis) if id(x) in sharded else replicated(mesh), state)


def abstract(tree: Any) -> Any:
    """ShapeDtypeStructs with the leaves' shardings, e.g. the target of an orbax restore."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), tree)


def fetch(tree: Any) -> Any:
    """Host (NumPy) copies of replicated arrays (metrics, counters), also where other processes hold devices
    of the mesh and ``jax.device_get`` would refuse."""
    def get(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            if not x.is_fully_replicated:
                raise ValueError(f"fetch: a {x.shape} array sharded over processes is not a replicated value")
            x = x.addressable_data(0)
        return np.asarray(x)
    return jax.tree.map(get, tree)


def is_main() -> bool:
    """True in the process that logs (process 0; the only one without jax.distributed)."""
    return jax.process_index() == 0
