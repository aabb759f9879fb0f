"""Sharding a batch of episodes over all devices (single or multi host) with `jax.sharding`.

A 1-D `Mesh` over every device (`jax.devices()`, i.e. all hosts' devices) with the axis name `AXIS`; the
leading (episode) axis of every leaf is split over it (`NamedSharding(mesh, P(AXIS))`). Per-episode work
is embarrassingly parallel, so batched functions run under `jax.shard_map`: each device runs its slice,
no communication. The batch must be a multiple of the device count: `padded_size`.

Multi-host (multi-process): call `initialize_distributed()` in every process before any other JAX
computation. It calls `jax.distributed.initialize(coordinator_address, num_processes, process_id)`; an
argument left None is taken from JAX_COORDINATOR_ADDRESS (read by JAX itself), JAX_NUM_PROCESSES,
JAX_PROCESS_ID (read here: jax 0.11.2 does not), and what is still None is auto-detected by JAX from the
cluster (SLURM, Open MPI, Kubernetes, Cloud TPU; `jax._src.clusters`). Then the mesh spans all processes'
devices, `global_array` builds the global index array from a host-side NumPy array known to every process,
`gather` returns the full result on every process and `broadcast_json` gives every process process 0's
decision (what to run), so the processes never run different collective programs.

CPU: each process contributes its CPU device(s); cross-process collectives (the all-gather) use Gloo over
TCP, which is jax 0.11.2's default (`jax_cpu_collectives_implementation = "gloo"`; older versions needed
that option set before the first computation). Tested with two processes on localhost
(tests/test_sweep.py::test_distributed_two_processes_equal_one; docs/sweep_runs.md).
"""

from __future__ import annotations

import json
import os
from typing import Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

AXIS = "episodes"


def initialize_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None, **kwargs) -> None:
  """`jax.distributed.initialize(...)` (multi-process runs; call before any other JAX computation).

  None arguments: JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID if set, else JAX's cluster
  auto-detection (module docstring). `kwargs` go to `jax.distributed.initialize` unchanged.
  """
  env = os.environ
  if num_processes is None and env.get("JAX_NUM_PROCESSES"):
    num_processes = int(env["JAX_NUM_PROCESSES"])
  if process_id is None and env.get("JAX_PROCESS_ID"):
    process_id = int(env["JAX_PROCESS_ID"])
  jax.distributed.initialize(coordinator_address=coordinator_address, num_processes=num_processes,
                             process_id=process_id, **kwargs)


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
  whose every leaf has the leading axis split. The first `n_replicated` arguments are replicated.

  shard_map's type check of the varying mesh axes stays on (its default check_vma): a loop carry or switch branch
  in `fn` that starts as a constant and meets the sharded data must be typed as the data
  (`qpjax.numerics.match_varying`), as the solvers, plants, runner and distance rows do."""
  def wrapped(*args):
    in_specs = tuple([P()] * n_replicated + [P(AXIS)] * (len(args) - n_replicated))
    return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=P(AXIS))(*args)
  return jax.jit(wrapped)


def gather(tree):
  """The full (unsharded) value of every leaf as NumPy, on every process."""
  if jax.process_count() == 1:
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))
  from jax.experimental import multihost_utils
  return jax.tree_util.tree_map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))


def broadcast_json(obj):
  """Process 0's JSON-able `obj` on every process (`obj` is ignored on the others); identity with one process."""
  if jax.process_count() == 1:
    return obj
  from jax.experimental import multihost_utils
  data = np.frombuffer(json.dumps(obj).encode(), np.uint8) if jax.process_index() == 0 else np.zeros(0, np.uint8)
  n = int(np.asarray(multihost_utils.broadcast_one_to_all(np.array([data.size], np.int32)))[0])
  buf = np.zeros(n, np.uint8)
  if jax.process_index() == 0:
    buf[:] = data
  return json.loads(np.asarray(multihost_utils.broadcast_one_to_all(buf)).tobytes().decode())
