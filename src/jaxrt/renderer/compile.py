"""Compiling a render's programs: each device program jitted and split over the devices, traced
and lowered on the caller's thread, compiled by XLA in a worker thread, and kept for the rest of
the process.

A render queues its programs in the order it uses them (:func:`program_for`), so that the next
program is traced while the last one compiles; a chain of programs is traced from the previous
program's output shapes (:func:`abstract`), without running anything.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import jax
import jax.numpy as jnp
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from .. import devices


def program(body, in_specs, out_specs, *, shading=True):
    """``body`` jitted and split over the devices (the cached ``*_program`` functions take
    the device count only so that it is part of their cache keys). ``shading``: a program of
    a few passes over the rays, compiled for a short compile (:data:`SHADING_OPTIONS`)."""
    fn = jax.jit(
        jax.shard_map(
            body, mesh=devices.mesh(), in_specs=in_specs, out_specs=out_specs, check_vma=False
        )
    )
    if shading:
        _SHADING.add(fn)
    _OUT_SPECS[fn] = out_specs
    return fn


#: XLA-CPU compiler options for the shading programs: XLA's older kernel emitter compiles a
#: kernel in about a third of the time of its newer one, and the shading programs have many
#: kernels that each run once or a few times per level, so their compile shrinks and their run
#: does not grow. The traversal keeps the newer emitter: its loop runs much slower with the
#: older one (docs/performance.md, "Compile time").
SHADING_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
_SHADING: set = set()
_OUT_SPECS: dict = {}  # each program's out_specs (the split of its outputs)


def _compile(lowered, shading: bool):
    """``lowered.compile()``, with :data:`SHADING_OPTIONS` for a shading program on CPU
    (a JAX that does not know the option compiles with its defaults)."""
    if shading and devices.platform() == "cpu":
        try:
            return lowered.compile(compiler_options=SHADING_OPTIONS)
        except Exception as e:  # noqa: BLE001 (XLA raises its own runtime error type)
            if "compile option" not in str(e):
                raise
    return lowered.compile()


# Programs compiled in this process, by program and argument shapes: the compile (running
# in a worker thread) and the program's outputs as :func:`abstract` gives them.
COMPILED: dict = {}
_compile_pool = None


def program_for(fn, *args) -> tuple[Future, Any]:
    """Start compiling ``fn`` for ``args`` (arrays or their shapes), unless it was compiled in
    this process before; returns (the compile's future, the outputs' shapes and splits).

    Tracing and lowering run here (they hold the GIL); XLA's compile runs in one of two
    worker threads, so that the next program is traced while the last one compiles."""
    global _compile_pool
    avals = tuple((a.shape, a.dtype) for a in jax.tree_util.tree_leaves(args))
    key = (fn, jax.tree_util.tree_structure(args), avals)
    entry = COMPILED.get(key)
    if entry is None:
        traced = fn.trace(*args)
        # Traced.out_info is newer than jit(...).trace; older JAX traces once more for it.
        info = getattr(traced, "out_info", None)
        outs = abstract(jax.eval_shape(fn, *args) if info is None else info, _OUT_SPECS[fn])
        lowered = traced.lower()
        if _compile_pool is None:
            _compile_pool = ThreadPoolExecutor(2, thread_name_prefix="jaxrt-compile")
        future = _compile_pool.submit(_compile, lowered, fn in _SHADING)
        entry = COMPILED[key] = (future, outs)
    return entry


def abstract(out_info, out_specs):
    """Outputs' shapes and dtypes with the devices' split (what the next program of a chain is
    compiled for): ``out_specs`` is the program's (a prefix of the outputs' tree)."""
    mesh = devices.mesh()

    def typed(spec, sub):
        return jax.tree.map(
            lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=NamedSharding(mesh, spec)),
            sub,
        )

    return jax.tree.map(typed, out_specs, out_info, is_leaf=lambda x: isinstance(x, P))


def prior_like(rays):
    """The shapes of the outside hits of ``rays`` (t, prim), as the traversal takes them."""
    d = rays.dx
    return (d, jax.ShapeDtypeStruct(d.shape, jnp.int32, sharding=d.sharding))


def finish(future):
    """The compiled program of a :func:`program_for` future (a failed compile is forgotten,
    so that a later call tries again, and raised)."""
    try:
        return future.result()
    except BaseException:
        for key, (f, _) in list(COMPILED.items()):
            if f is future:
                del COMPILED[key]
        raise
