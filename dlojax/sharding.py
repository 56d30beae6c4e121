"""A batch of frames sharded over the devices: JAX's engine for many cores and GPUs.

Frames are independent, so a batched kernel runs on every device of a one-axis
:class:`jax.sharding.Mesh` at once, each on its share of the frames
(:func:`jax.shard_map`): the same program a device, the shares padded to one size by
repeating the batch's final frame, the padding dropped from the result. A frame's labels
do not depend on how the batch was cut; its score may move by float32 ulps between
programs of other batch sizes, and its confidence (a posterior over the chains the beams
kept, which an ulp can change far from the best) by more.

On a CPU, JAX makes one device of all the cores unless asked before it starts
(``jax_num_cpu_devices``): :func:`use_cpu_cores` asks for one a core, and the command
line calls it. With a single device, :func:`map_frames` falls back on
:func:`dlojax.parallel.map_slices` (threads), which is how a library user who has not
asked gets the cores.

Several processes, on one machine or many, join one job with :func:`start_processes`
(``jax.distributed``): the mesh then spans every process's devices, each process holds
the whole batch (every process reads the same input), computes the frames of its own
devices, and gets every frame back, so that the code after a kernel runs as in one
process. Every process must make the same calls in the same order.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Hashable
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from dlojax import xla
from dlojax.parallel import MIN_SLICE, concrete, env_count, inside_slice, map_slices, workers

__all__ = ["use_cpu_cores", "start_processes", "frame_mesh", "map_frames", "AXIS"]

AXIS = "frames"
"""The mesh axis the batch is sharded over."""


def use_cpu_cores(n: int | None = None) -> int:
    """Ask JAX for ``n`` CPU devices (default: the environment variable
    ``DLOJAX_CPU_DEVICES``, else :func:`dlojax.parallel.workers`, one a core), so that
    :func:`map_frames` shards a batch over the cores. Only before JAX has started its
    CPU backend (the first computation); afterwards, and where ``JAX_NUM_CPU_DEVICES`` or
    ``XLA_FLAGS`` already choose, nothing changes. Returns the CPU devices there are (or
    will be)."""
    if n is None:
        n = env_count("DLOJAX_CPU_DEVICES") or workers()
    n = int(n)
    if n < 1:
        raise ValueError(f"the number of CPU devices must be >= 1, got {n}")
    chosen = ("JAX_NUM_CPU_DEVICES" in os.environ
              or "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""))
    if chosen or _backend_started():
        return len(jax.devices("cpu"))
    jax.config.update("jax_num_cpu_devices", n)
    return n


def start_processes(coordinator: str | None = None, num_processes: int | None = None,
                    process_id: int | None = None) -> int:
    """Joins this process to a job of ``num_processes`` (:func:`jax.distributed.initialize`),
    so that :func:`map_frames` shards batches over the devices of all of them.

    Args:
        coordinator: ``host:port`` of process 0 (default: the environment variable
            ``JAX_COORDINATOR_ADDRESS``).
        num_processes: processes in the job (default: ``JAX_NUM_PROCESSES``).
        process_id: this one's index, 0 to ``num_processes - 1`` (default:
            ``JAX_PROCESS_ID``).

    Returns:
        The processes in the job: 1, doing nothing, where none of the three is given (or
        there is one process). Call before the first computation, after
        :func:`use_cpu_cores`.

    Raises:
        ValueError: some of the three given and not the others, or out of range.
    """
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS") or None
    if num_processes is None:
        num_processes = env_count("JAX_NUM_PROCESSES")
    if process_id is None:
        process_id = env_count("JAX_PROCESS_ID", minimum=0)
    given = {"coordinator address": coordinator, "number of processes": num_processes,
             "process id": process_id}
    if all(v is None for v in given.values()):
        return 1
    missing = [k for k, v in given.items() if v is None]
    if missing:
        raise ValueError(f"a job of several processes needs the {', '.join(missing)} too "
                         "(--coordinator HOST:PORT, --num-processes P, --process-id I)")
    if int(num_processes) < 1 or not 0 <= int(process_id) < int(num_processes):
        raise ValueError(f"the process id must be 0 to {int(num_processes) - 1} and the "
                         f"number of processes at least 1, got {process_id} of {num_processes}")
    host, _, port = str(coordinator).rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"the coordinator address must be HOST:PORT, got {coordinator!r}")
    if int(num_processes) == 1:
        return 1
    jax.distributed.initialize(str(coordinator), int(num_processes), int(process_id))
    return int(num_processes)


def _backend_started() -> bool:
    from jax._src import xla_bridge  # no public query; the config raises once started

    return bool(getattr(xla_bridge, "_backends", {}))


@functools.cache
def _mesh(devices: tuple) -> Mesh:
    return Mesh(np.asarray(devices, dtype=object), (AXIS,))


def frame_mesh() -> Mesh:
    """The one-axis mesh (axis :data:`AXIS`) over this process's devices of the default
    backend: the first ``DLOJAX_DEVICES`` of them where that environment variable is set
    (1: no sharding), else all; in a job of several processes, every process's devices."""
    if jax.process_count() > 1:
        return _mesh(tuple(jax.devices()))
    devices = tuple(jax.local_devices())
    n = env_count("DLOJAX_DEVICES")
    return _mesh(devices if n is None else devices[:n])


@functools.lru_cache(maxsize=64)
def _sharded(kernel: Callable, static: tuple, n_batched: int, n_shared: int, mesh: Mesh):
    fn = functools.partial(kernel, **dict(static))
    specs = (PartitionSpec(AXIS),) * n_batched + (PartitionSpec(),) * n_shared
    body = jax.shard_map(fn, mesh=mesh, in_specs=specs,
                         out_specs=PartitionSpec(AXIS), check_vma=False)
    opts = xla.compiler_options()
    return jax.jit(body, **({} if opts is None else dict(compiler_options=opts)))


def map_frames(kernel: Callable[..., Any], batched: tuple, shared: tuple = (),
               static: dict[str, Hashable] | None = None, *, min_frames: int = MIN_SLICE):
    """``kernel(*batched, *shared, **static)`` over the devices, frame by frame.

    Args:
        kernel: a pure function of arrays (B, ...) ``batched``, pytrees ``shared`` (the
            same for every frame: parameters, the spec) and hashable keywords ``static``
            (options), returning a pytree of arrays (B, ...) whose frame i depends on the
            inputs' frame i only. A module-level function: its compiled program is kept
            for the next call by identity.
        batched: arrays sharing the leading batch axis B, or None (passed on).
        shared: pytrees replicated on every device.
        static: keywords fixed at compile time.
        min_frames: fewest frames a device; a shorter batch runs on one.

    Returns:
        The pytree the kernel returns, as jax arrays on the default device. With one
        device, or inside a trace, or inside a slice of :func:`dlojax.parallel.map_slices`,
        the kernel is called on the whole batch (threads cut it where there is one
        device and several cores).
    """
    static = {} if static is None else dict(static)
    call = functools.partial(kernel, **static)
    b = next(x for x in batched if x is not None).shape[0]
    mesh = frame_mesh()
    d = mesh.devices.size
    leaves = jax.tree_util.tree_leaves((batched, shared))
    if inside_slice() or not all(map(concrete, leaves)):
        return call(*batched, *shared)
    if d < 2:  # one device: threads over the cores
        return map_slices(lambda *a: call(*a, *shared), *batched, min_slice=min_frames)
    d = min(d, b // max(int(min_frames), 1))
    several = jax.process_count() > 1
    if d < 2 or (several and d < mesh.devices.size):  # (every process: the whole batch)
        return call(*batched, *shared)
    if d < mesh.devices.size:
        mesh = _mesh(tuple(mesh.devices.flat)[:d])
    size = -(-b // d) * d
    idx = np.minimum(np.arange(size), b - 1)
    parts = [np.asarray(x)[idx] if size > b and x is not None else x for x in batched]
    fn = _sharded(kernel, tuple(sorted(static.items())), len(parts), len(shared), mesh)
    if several:
        return _across_processes(fn, parts, shared, mesh, b)
    out = fn(*parts, *shared)
    home = jax.devices()[0]
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, home)[:b], out)


def _across_processes(fn, parts, shared, mesh: Mesh, b: int):
    """``fn`` over a mesh spanning several processes: every process holds the whole
    (padded) batch and gives its devices their frames; every frame comes back to all."""
    from jax.experimental import multihost_utils

    frames = jax.sharding.NamedSharding(mesh, PartitionSpec(AXIS))
    parts = [x if x is None else jax.make_array_from_callback(
        np.shape(x), frames, lambda i, x=np.asarray(x): x[i]) for x in parts]
    shared = multihost_utils.host_local_array_to_global_array(
        jax.tree_util.tree_map(np.asarray, tuple(shared)), mesh, PartitionSpec())
    out = fn(*parts, *shared)
    gathered = multihost_utils.process_allgather(out, tiled=True)
    return jax.tree_util.tree_map(lambda x: jax.numpy.asarray(x[:b]), gathered)
