"""The closed loop's batched kernels with their trial axis split over the local JAX devices.

Trials are independent rows, so a kernel over B trials is the same kernel over each device's
slice of them: ``trial_parallel(mesh)(fn)`` runs ``fn`` under ``jax.shard_map`` on a 1-D
``("trials",)`` mesh, every device computing exactly the per-row program it would compute on
one device, on its share of the rows. A batch that the devices do not divide is padded with
copies of its first row and the padding dropped from the outputs, so any chunk size works.

With one device (``trial_mesh`` returns None) ``trial_parallel(None)`` returns the kernel
itself: the compiled programs, and so every number and every timing, are those of a loop
that never heard of sharding.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

AXIS = "trials"


def trial_mesh(devices: Sequence | None = None) -> Mesh | None:
    """A 1-D mesh over ``devices`` (default: every local device), or None for a single one."""
    devices = list(jax.local_devices() if devices is None else devices)
    if not devices:
        raise ValueError("trial_mesh needs at least one device")
    return Mesh(np.array(devices), (AXIS,)) if len(devices) > 1 else None


def _pad_rows(x, rows: int):
    if x.shape[0] == rows:
        return x
    fill = jnp.broadcast_to(x[:1], (rows - x.shape[0],) + x.shape[1:])
    return jnp.concatenate([x, fill])


def trial_parallel(mesh: Mesh | None) -> Callable:
    """``wrap(fn, replicated=())``: ``fn`` with the leading axis of every argument not listed
    in ``replicated`` (positions) and of every output split over ``mesh``. Call it inside a
    ``jax.jit``; without a mesh it returns ``fn`` unchanged."""

    def wrap(fn: Callable, replicated: Sequence[int] = ()) -> Callable:
        if mesh is None:
            return fn
        devices = mesh.devices.size

        def sharded(*args):
            batched = [i for i in range(len(args)) if i not in replicated]
            b = jax.tree.leaves(args[batched[0]])[0].shape[0]
            rows = -(-b // devices) * devices
            padded = [jax.tree.map(lambda x: _pad_rows(x, rows), a) if i in batched else a
                      for i, a in enumerate(args)]
            specs = tuple(PartitionSpec(AXIS) if i in batched else PartitionSpec() for i in range(len(args)))
            out = jax.shard_map(fn, mesh=mesh, in_specs=specs, out_specs=PartitionSpec(AXIS),
                                check_vma=False)(*padded)
            return out if rows == b else jax.tree.map(lambda x: x[:b], out)

        return sharded

    return wrap


def mesh_key(mesh: Mesh | None) -> tuple[int, ...] | None:
    """A hashable stand-in for a mesh (its device ids), for caches keyed on it."""
    return None if mesh is None else tuple(int(d.id) for d in mesh.devices.flat)
