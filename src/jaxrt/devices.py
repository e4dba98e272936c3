"""CPU devices: one JAX host device per core, running work split across them, and host
buffers that the CPU devices share instead of copying (:func:`host_empty`).

On XLA-CPU a single device runs the small operations of a traversal loop on a thread pool
that spans every core, and the hand-offs between threads at each loop iteration cost more
than they gain (measured on the tree scene's primary rays: 0.61 Mrays/s on 2 cores vs 0.91
pinned to one). One device per core, with the work split between the devices, avoids that
(1.40 Mrays/s on the same rays; ``benchmarks/RESULTS.md``).

:func:`configure` asks JAX for one CPU device per core in this process's affinity mask. It
must run before JAX starts its backend, so ``import jaxrt`` calls it. Before JAX is imported,
it sets ``JAX_NUM_CPU_DEVICES`` in this process's environment (JAX reads it when imported, so
``import jaxrt`` need not import JAX); processes started from this one inherit it, marked as
jaxrt's choice by ``JAXRT_SET_CPU_DEVICES``, so that jaxrt in a child chooses anew. Once JAX
is imported it sets the ``jax_num_cpu_devices`` option instead, and if JAX is already running
it leaves the device count as it is. ``JAXRT_CPU_DEVICES=N`` in the environment chooses N (1
turns the splitting off); a device count the user gave (``JAX_NUM_CPU_DEVICES``, or an
``XLA_FLAGS`` host device count) wins. Where JAX will run on a GPU or TPU (``JAX_PLATFORMS``
names one first, or one of JAX's accelerator plugins is installed) it sets nothing, and the
work is split over the accelerators. In a multi-process job (:mod:`jaxrt.processes`) each
process splits its share over its own devices (``jax.local_devices()``).
"""

from __future__ import annotations

import functools
import os
import sys

import numpy as np

__all__ = [
    "configure",
    "count",
    "platform",
    "mesh",
    "interleave",
    "replicate",
    "split",
    "host_empty",
    "host_full",
    "HOST_ALIGN",
]

AXIS = "packets"

# Set beside JAX_NUM_CPU_DEVICES when configure() set it, so that a process started from this
# one (which inherits both) tells jaxrt's choice from its user's and chooses anew.
_MARK = "JAXRT_SET_CPU_DEVICES"


def configure() -> int | None:
    """Request one CPU device per core; returns the number requested, or None if unchanged.

    Nothing is changed where JAX will run on an accelerator: when ``JAX_PLATFORMS`` names
    another platform first, or a GPU or TPU plugin of JAX is installed (:func:`_accelerated`).
    """
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return None
    if _accelerated():
        return None
    given = os.environ.get("JAX_NUM_CPU_DEVICES")
    if given is not None and os.environ.get(_MARK) != given:
        return None  # the user's own choice (one this function made in a parent is redone)
    wanted = os.environ.get("JAXRT_CPU_DEVICES")
    try:
        n = int(wanted) if wanted else len(os.sched_getaffinity(0))
    except (ValueError, AttributeError):
        n = os.cpu_count() or 1
    n = max(1, n)
    if "jax" not in sys.modules:  # read by JAX when it is imported: no need to import it now
        os.environ["JAX_NUM_CPU_DEVICES"] = os.environ[_MARK] = str(n)
        return n
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # the backend is already running: keep its devices
        return None
    return n


# JAX's accelerator plugins (each a module that JAX finds when it starts its backends).
_PLUGINS = (
    "jax_cuda12_plugin",
    "jax_cuda13_plugin",
    "jax_rocm60_plugin",
    "jax_rocm7_plugin",
    "jax_plugins.xla_cuda12",
    "jax_plugins.xla_cuda13",
    "jax_plugins.xla_rocm60",
    "jax_plugins.xla_rocm7",
    "libtpu",
)


def _accelerated() -> bool:
    """Whether JAX will use an accelerator: ``JAX_PLATFORMS`` names a platform other than
    cpu first, or (``JAX_PLATFORMS`` unset) one of JAX's GPU or TPU plugins is installed.
    Decided without importing JAX (its backends must not start before :func:`configure`)."""
    import importlib.util

    chosen = os.environ.get("JAX_PLATFORMS", "").strip()
    if chosen:
        return chosen.split(",")[0].strip().lower() != "cpu"
    for name in _PLUGINS:
        try:
            if importlib.util.find_spec(name) is not None:
                return True
        except (ImportError, ValueError):  # a parent package missing
            continue
    return False


def count() -> int:
    """The number of devices work is split across: this process's own (in a multi-process
    job, :mod:`jaxrt.processes`, each process splits its share over its local devices)."""
    import jax

    return jax.local_device_count()


def platform() -> str:
    """The devices' platform: "cpu", "gpu", ..."""
    import jax

    return jax.local_devices()[0].platform


@functools.cache
def mesh():
    """A one-axis mesh over this process's devices."""
    import jax
    from jax.sharding import Mesh

    return Mesh(np.array(jax.local_devices()), (AXIS,))


def interleave(a: np.ndarray, n: int) -> np.ndarray:
    """Reorder rows so that a contiguous split over n devices deals them out in turn.

    Row i goes to device i % n, which balances the work between devices when neighbouring
    rows (image tiles) cost about the same.
    """
    k = a.shape[0] // n
    return a.reshape(k, n, *a.shape[1:]).swapaxes(0, 1).reshape(a.shape)


# ----------------------------------------------------------------------------------------------
# Host buffers the CPU devices share instead of copying
# ----------------------------------------------------------------------------------------------
#: XLA's CPU client takes a NumPy array's buffer as a device buffer, without a copy, when the
#: buffer is aligned to this many bytes (NumPy aligns its own to 16); every CPU device of a
#: replicated array then shares that one buffer. Copying instead cost ~1 ms per MB (the
#: sphereflake's 64 MB node table: 50-65 ms, and again for each device it was replicated on).
HOST_ALIGN = 64


def host_empty(shape, dtype, *, zeros: bool = False) -> np.ndarray:
    """An uninitialised NumPy array whose buffer is :data:`HOST_ALIGN`-aligned, so that
    ``jax.device_put`` on CPU devices (one, replicated or split, where each device's part is
    aligned too) uses it in place. Write it before it is put on a device, never after: the
    devices would see the change. ``zeros``: zero-filled, by the allocator (the pages of a
    large array are then only touched where written)."""
    dtype = np.dtype(dtype)
    shape = (shape,) if isinstance(shape, int | np.integer) else tuple(shape)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    raw = (np.zeros if zeros else np.empty)(nbytes + HOST_ALIGN, np.uint8)
    skip = -raw.ctypes.data % HOST_ALIGN
    return raw[skip : skip + nbytes].view(dtype).reshape(shape)


def host_full(shape, value, dtype) -> np.ndarray:
    """:func:`host_empty` filled with ``value``."""
    if value == 0:
        return host_empty(shape, dtype, zeros=True)
    out = host_empty(shape, dtype)
    out.fill(value)
    return out


def _shareable(x, replicated: bool):
    """A leaf of a pytree about to be put on the devices, in the form the CPU devices share
    without a copy: a JAX array on one CPU device as a NumPy view of its (aligned) buffer;
    and, to be ``replicated``, a NumPy array of a few kilobytes or more copied once into an
    aligned buffer (instead of once per device)."""
    import jax

    if isinstance(x, jax.Array):
        if len(x.sharding.device_set) == 1 and x.is_fully_addressable:
            if next(iter(x.sharding.device_set)).platform == "cpu":
                return np.asarray(x)
        return x
    if replicated and isinstance(x, np.ndarray) and x.nbytes >= 4096 and x.ctypes.data % HOST_ALIGN:
        out = host_empty(x.shape, x.dtype)
        np.copyto(out, x)
        return out
    return x


def _put(tree, spec, replicated: bool):
    import jax
    from jax.sharding import NamedSharding

    if platform() == "cpu":
        tree = jax.tree.map(lambda x: _shareable(x, replicated), tree)
    return jax.device_put(tree, NamedSharding(mesh(), spec))


def replicate(tree):
    """Put a pytree of arrays on every device (CPU devices share one buffer: no copy of an
    array already on a CPU device, or of an aligned NumPy array, see :func:`host_empty`)."""
    from jax.sharding import PartitionSpec

    return _put(tree, PartitionSpec(), True)


def split(tree):
    """Split a pytree of arrays over the devices along their first axis (on CPU devices
    without a copy where each device's part of a NumPy array is aligned)."""
    from jax.sharding import PartitionSpec

    return _put(tree, PartitionSpec(AXIS), False)
