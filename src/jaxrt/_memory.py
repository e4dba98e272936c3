"""Memory estimates of scenes and trees, checked before anything large is allocated.

A scene generator or :func:`jaxrt.build` asks :func:`check` whether its estimate fits the
machine (:func:`machine_memory`: physical memory, or a smaller cgroup limit) and refuses with a
:class:`~jaxrt.errors.SceneError` that gives the estimate, rather than allocating until the
system kills the process. The figures are fitted from peak resident set sizes measured in fresh
processes (``/usr/bin/time -v``, benchmarks/RESULTS.md, "Big scenes"): the sphereflake at size
factors 5..7 (66 432 .. 5 380 842 spheres) and the SPD tree at size factor 16 (5 767 126
triangles), built with KD and BSP and, at size factor 7, rendered at 1024x1024. The peaks there
were 0.83 GiB to generate balls SF7, 3.7 GiB to generate tree SF16, and 5.5 GiB (KD) and
3.4 GiB (BSP) to build and render balls SF7; the estimates below give 2.0, 6.2, 8.7 and 5.5 GiB
for those (:data:`MARGIN` on top of the fitted figures).

This module imports nothing of jaxrt but its errors.
"""

from __future__ import annotations

import os

from .errors import SceneError

__all__ = [
    "GIB",
    "MARGIN",
    "machine_memory",
    "device_memory",
    "sphereflake_bytes",
    "tree_scene_bytes",
    "build_bytes",
    "frozen_bytes",
    "check",
]

GIB = 1024**3

#: Every estimate is the fitted figure times this (what is not measured: other builders'
#: parameters, other scenes' trees, allocator slack).
MARGIN = 1.5

#: A process with JAX started and a render's programs compiled: 0.40 GiB measured for balls
#: SF3 rendered at 64x64, 0.53-0.58 GiB for balls SF4 and SF5 with three 256x256 renders
#: (benchmarks.scaling), all included.
BASE_BYTES = 512 * 1024**2

#: Generating the sphereflake, per sphere: 0.79 GiB above the bare process at SF7 (the
#: finished scene keeps about 60 B of them: centre, radius, material).
SPHEREFLAKE_BYTES = 160

#: Generating the tessellated SPD tree, per branch (44 triangles): 3.64 GiB above the bare
#: process at SF16, 131 071 branches (the finished scene keeps about 150 B per triangle).
TREE_BRANCH_BYTES = 30_000

#: Per padded row of the primitive table (rows padded to a power of two): the float64 rows
#: packed (96 B) and their float32 copy (48 B), the vertex normals (36 B), the material (4 B)
#: and a one-kind tree's narrow rows (up to 40 B).
ROW_BYTES = 224

#: Building a tree and rendering it at 1024x1024, per primitive, beyond the scene, the rows
#: and the base: balls SF7 peaked at 5.47 GiB with KD (9.0 M nodes, 2.70 references per
#: primitive) and 3.38 GiB with BSP (2.1 M nodes, 1.75), from which the bare process
#: (0.04 GiB), the RSS left by the scene's generation (0.31 GiB above it; its arrays hold
#: 0.18 GiB) and 8 388 608 padded rows are taken. Brute force builds nothing. The BVH's
#: build peaked at 0.89 of the KD build's on balls SF6 (980 against 1,095 bytes per primitive
#: above the scene, rows included): its figure is KD's scaled so.
TREE_BYTES = {"kd": 680, "bsp": 260, "bvh": 610, "none": 0}

#: On the device, per padded node of a frozen tree (axis, split, child, count, a float32 box
#: and the packed node row of 16 words), per padded leaf reference, and per padded primitive
#: row (the row, the vertex normals and the material), as :func:`jaxrt.tree.freeze` and
#: :func:`jaxrt.primitives.pack_primitives` lay them out.
DEVICE_NODE_BYTES = 104
DEVICE_REFERENCE_BYTES = 4
DEVICE_ROW_BYTES = 88


def machine_memory() -> int | None:
    """Physical memory in bytes, or a smaller cgroup (container) limit; None if unknown."""
    limits = []
    try:
        limits.append(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        pass
    for name in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(name) as fh:
                text = fh.read(64).strip()
        except OSError:
            continue
        if text.isdigit():
            limits.append(int(text))
    limits = [m for m in limits if m > 0]
    return min(limits) if limits else None


def device_memory() -> int | None:
    """The memory of the default JAX device in bytes, when it is an accelerator that reports
    it; None for the CPU (whose arrays live in the machine's memory, which
    :func:`machine_memory` covers) or when unknown."""
    import jax

    try:
        device = jax.devices()[0]
        if device.platform == "cpu":
            return None
        stats = device.memory_stats() or {}
    except Exception:  # noqa: BLE001 - a backend without the query: no check
        return None
    limit = stats.get("bytes_limit")
    return int(limit) if limit else None


def _bucket(n: int) -> int:
    """The next power of two at or above ``n`` (as :func:`jaxrt._padding.bucket_size`)."""
    return 1 << max(int(n) - 1, 0).bit_length()


def sphereflake_bytes(spheres: int) -> int:
    """Estimated peak bytes of generating a sphereflake of ``spheres`` spheres."""
    return int(MARGIN * (BASE_BYTES + SPHEREFLAKE_BYTES * spheres))


def tree_scene_bytes(branches: int) -> int:
    """Estimated peak bytes of generating an SPD tree of ``branches`` branches."""
    return int(MARGIN * (BASE_BYTES + TREE_BRANCH_BYTES * branches))


def build_bytes(kind: str, primitives: int, scene_bytes: int) -> int:
    """Estimated peak bytes of building a tree of ``kind`` and rendering through it.

    Arguments:
        kind: "kd", "bsp", "bvh" or "none".
        primitives: the scene's primitive count.
        scene_bytes: what the scene's own arrays hold (already allocated, counted once).

    Returns:
        ``scene_bytes + MARGIN * (BASE_BYTES + ROW_BYTES * rows + TREE_BYTES[kind] *
        primitives)``, rows being the primitive count padded to a power of two.
    """
    rows = _bucket(primitives)
    work = BASE_BYTES + ROW_BYTES * rows + TREE_BYTES[kind] * primitives
    return int(scene_bytes + MARGIN * work)


def frozen_bytes(
    nodes: int, references: int, rows: int, narrow_columns: int = 0, leaf_columns: int = 0
) -> int:
    """Device bytes of a frozen tree and its primitive table, from their padded sizes.

    Arguments:
        nodes, references: the tree's node and leaf reference counts (padded here).
        rows: the primitive table's rows (already padded).
        narrow_columns: float32 columns per row of a one-kind tree's narrow rows, else 0.
        leaf_columns: float32 columns per reference of the tree's rows in leaf order
            (``FrozenTree.leaf_rows``), else 0.
    """
    return (
        DEVICE_NODE_BYTES * _bucket(nodes)
        + (DEVICE_REFERENCE_BYTES + 4 * leaf_columns) * _bucket(references)
        + (DEVICE_ROW_BYTES + 4 * narrow_columns) * rows
    )


def check(need: int, what: str, advice: str, have: int | None = None, where="this machine's"):
    """Refuse ``what`` if its estimate ``need`` exceeds the memory available.

    Arguments:
        need: the estimate in bytes.
        what: what needs it, as the message starts ("balls at size factor 7").
        advice: what to do instead, as the message ends.
        have: the memory to compare with; None asks :func:`machine_memory`.
        where: whose memory ``have`` is, for the message.

    Raises:
        SceneError: ``need > have``; the message gives both in GiB and the advice. Nothing is
            refused when the memory is unknown.
    """
    if have is None:
        have = machine_memory()
    if have is not None and need > have:
        raise SceneError(
            f"{what} needs about {need / GIB:.1f} GiB of memory (estimated), more than "
            f"{where} {have / GIB:.1f} GiB; {advice}"
        )
