"""Sharding a batch of episodes over all devices (single or multi host) with `jax.sharding`.

A 1-D `Mesh` over every device (`jax.devices()`, i.e. all hosts' devices) with the axis name `AXIS`; the
leading (episode) axis of every leaf is split over it (`NamedSharding(mesh, P(AXIS))`). Per-episode work
is embarrassingly parallel, so batched functions run under `jax.shard_map`: each device runs its slice,
no communication. The batch must be a multiple of the device count: `padded_size`.

Multi-host: call `initialize_distributed()` (= `jax.distributed.initialize()`, which reads the coordinator
address, process count and id from the cluster environment or its arguments) in every process before any
other JAX call; then the mesh spans all processes' devices, `global_array` builds the global index array
from a host-side NumPy array known to every process, and `gather` returns the full result on every host.
"""

from __future__ import annotations

from typing import Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

AXIS = "episodes"


def initialize_distributed(**kwargs) -> None:
  """`jax.distributed.initialize(**kwargs)` (multi-host runs; call before any other JAX call)."""
  jax.distributed.initialize(**kwargs)


def episode_mesh(devices=None) -> Mesh:
  """1-D mesh over `devices` (default: all global devices) with axis `AXIS`."""
  devs = jax.devices() if devices is None else list(devices)
  return Mesh(np.asarray(devs), (AXIS,))


def episode_sharding(mesh: Mesh) -> NamedSharding:
  """Leading axis split over the mesh."""
  return NamedSharding(mesh, P(AXIS))


def padded_size(n: int, mesh: Mesh) -> int:
  """Smallest multiple of the device count >= n."""
  d = mesh.size
  return -(-int(n) // d) * d


def global_array(x: np.ndarray, mesh: Mesh) -> jax.Array:
  """A global array sharded on its leading axis from a host array that every process holds in full."""
  x = np.asarray(x)
  return jax.make_array_from_callback(x.shape, episode_sharding(mesh), lambda idx: x[idx])


def shard_batched(fn: Callable, mesh: Mesh, *, n_replicated: int = 0) -> Callable:
  """jit(shard_map(fn)): `fn(*replicated, *batched)` maps batched pytrees (leading axis split) to a pytree
  whose every leaf has the leading axis split. The first `n_replicated` arguments are replicated."""
  def wrapped(*args):
    in_specs = tuple([P()] * n_replicated + [P(AXIS)] * (len(args) - n_replicated))
    return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=P(AXIS), check_vma=False)(*args)
  return jax.jit(wrapped)


def gather(tree):
  """The full (unsharded) value of every leaf as NumPy, on every process."""
  if jax.process_count() == 1:
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))
  from jax.experimental import multihost_utils
  return jax.tree_util.tree_map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))
