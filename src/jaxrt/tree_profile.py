"""A tree profiled by depth: what each level of a BSP tree, KD tree or BVH holds and what it
costs.

Per depth level (the root is depth 0): the nodes, interior nodes, leaves and empty leaves; the
primitive references per leaf (mean over all leaves, mean over non-empty leaves, max); and the
level's share of the tree's SAH cost (the tables of Havran's thesis, ch. 4). Levels are found
by walking the child links breadth first from the root, one vectorised NumPy step per level.

"Primitives per leaf" counts references: a primitive listed in several leaves counts in each.

The SAH cost of a tree (:attr:`~jaxrt.tree.TreeStats.sah_cost`) is a sum over its nodes,
``(C_T * sum_interior SA(n) + C_I * sum_leaves |l| SA(l)) / SA(root)``, so it splits exactly
into one term per level: :attr:`DepthLevel.sah_cost`, whose shares are
:attr:`DepthLevel.sah_share`.

Example:
    >>> import jaxrt
    >>> from jaxrt.tree_profile import depth_profile, format_depth_profiles, plot_depth_profiles
    >>> scene = jaxrt.scenes.get("balls", size_factor=1)
    >>> profiles = {k: depth_profile(jaxrt.build(scene, k).arrays) for k in ("bsp", "kd")}
    >>> print(format_depth_profiles(profiles))  # doctest: +SKIP
    >>> fig = plot_depth_profiles(profiles)  # doctest: +SKIP
    >>> fig.savefig("depth.png")  # doctest: +SKIP
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from jaxtyping import Int

from .errors import SceneError
from .tree import LEAF, TreeArrays

if TYPE_CHECKING:  # matplotlib is optional: imported inside plot_depth_profiles only
    from matplotlib.figure import Figure

__all__ = [
    "DepthLevel",
    "depth_profile",
    "node_depths",
    "format_depth_profiles",
    "plot_depth_profiles",
    "SahDepth",
    "sah_against_measured",
    "format_sah_against_measured",
    "pearson",
]


class DepthLevel(NamedTuple):
    """One depth level of a tree.

    Attributes:
        depth: the level (root = 0).
        nodes: nodes at this depth (``interior + leaves``).
        interior: interior (split) nodes.
        leaves: leaves, empty ones included.
        empty_leaves: leaves listing no primitive.
        references: primitive references listed by this level's leaves.
        mean_prims_per_leaf: ``references / leaves``, over all leaves (NaN without leaves).
        mean_prims_per_nonempty_leaf: ``references / (leaves - empty_leaves)`` (NaN without a
            non-empty leaf).
        max_prims_per_leaf: the fullest leaf's references (0 without leaves).
        interior_area: sum of the interior nodes' surface areas, relative to the root's (the
            chance that a ray through the scene box crosses one, summed).
        leaf_ref_area: sum over leaves of ``references * SA(leaf) / SA(root)``.
        sah_cost: this level's term of the SAH cost, ``C_T * interior_area + C_I *
            leaf_ref_area``: the terms of all levels sum to the tree's ``sah_cost``.
        sah_share: ``sah_cost`` over the tree's SAH cost: the shares sum to 1 over the levels
            (all 0 for a tree of cost 0, e.g. a scene without primitives).
    """

    depth: int
    nodes: int
    interior: int
    leaves: int
    empty_leaves: int
    references: int
    mean_prims_per_leaf: float
    mean_prims_per_nonempty_leaf: float
    max_prims_per_leaf: int
    interior_area: float
    leaf_ref_area: float
    sah_cost: float
    sah_share: float


def _tree_arrays(tree) -> TreeArrays:
    """The :class:`TreeArrays` of a tree or of an :class:`~jaxrt.Accel` (its ``arrays``)."""
    arrays = getattr(tree, "arrays", tree)
    if not isinstance(arrays, TreeArrays):
        raise SceneError(
            f"expected a TreeArrays or an Accel with a tree, got {type(tree).__name__}"
        )
    return arrays


class _Level(NamedTuple):
    """One level of the walk: its nodes' ids and boxes (float64, (3, m) corners)."""

    ids: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


def _walk(tree: TreeArrays, boxes: bool = True):
    """Yield the tree's levels from the root down, one vectorised step each: a level's interior
    nodes hand on their two children (left ``child``, right ``child + 1``) and, with
    ``boxes``, the children's boxes (the parent's box cut at the split plane, as in
    :func:`~jaxrt.tree.node_boxes`; a bounding volume hierarchy's own ``boxes``).

    Raises SceneError (a ValueError) when the arrays are not a tree: a child index outside the
    arrays, or a node reached twice (a cycle or a shared child; checked when the walk ends, or
    as soon as more nodes are reached than the tree has, so a cycle cannot loop forever).
    """
    n = tree.num_nodes
    if n == 0:
        return
    axis = np.asarray(tree.axis)
    child = np.asarray(tree.child, np.int64)
    split = np.asarray(tree.split, np.float64)
    ids = np.zeros(1, np.int64)
    lo = np.asarray(tree.lo, np.float64).reshape(3, 1) if boxes else None
    hi = np.asarray(tree.hi, np.float64).reshape(3, 1) if boxes else None
    seen = np.zeros(n, bool)
    reached, depth = 0, 0
    while ids.size:
        reached += ids.size
        if reached > n:
            raise SceneError(f"not a tree: more than its {n} nodes reached by depth {depth}")
        seen[ids] = True
        yield _Level(ids, lo, hi)
        inner = axis[ids] != LEAF
        left = child[ids[inner]]
        if left.size and (left.min() < 0 or left.max() + 1 >= n):
            raise SceneError(f"not a tree: a child index at depth {depth} is outside 0..{n - 1}")
        if boxes and tree.bvh:  # a hierarchy's boxes are its own, not cut by planes
            nxt = np.concatenate([left, left + 1])
            own = np.asarray(tree.boxes, np.float64)[nxt]
            lo, hi = own[:, :3].T, own[:, 3:].T
        elif boxes:
            ax = axis[ids[inner]].astype(np.int64)
            s = split[ids[inner]]
            cols = np.arange(left.size)
            lo_in, hi_in = lo[:, inner], hi[:, inner]
            hi_left, lo_right = hi_in.copy(), lo_in.copy()
            hi_left[ax, cols] = np.minimum(hi_in[ax, cols], s)
            lo_right[ax, cols] = np.maximum(lo_in[ax, cols], s)
            lo = np.concatenate([lo_in, lo_right], axis=1)
            hi = np.concatenate([hi_left, hi_in], axis=1)
        ids = np.concatenate([left, left + 1])
        depth += 1
    if reached != int(np.count_nonzero(seen)):
        raise SceneError("not a tree: a node is reached twice")


def node_depths(tree: TreeArrays) -> Int[np.ndarray, " N"]:
    """The depth of every node (root = 0), following the child links level by level.

    Arguments:
        tree: a :class:`~jaxrt.tree.TreeArrays` (or an :class:`~jaxrt.Accel`); only the child
            links are used, so the numbering need not be breadth first.

    Returns:
        (N,) int64 array; -1 for a node that no path from the root reaches.

    Raises:
        SceneError: a child index outside the tree, or a node reached twice (a cycle or a
            shared child): the arrays are not a tree.

    Example:
        >>> kd = jaxrt.build(jaxrt.scenes.get("balls", size_factor=2), "kd").arrays
        >>> np.bincount(node_depths(kd))[:4]  # nodes per level
        array([1, 2, 4, 4])
    """
    tree = _tree_arrays(tree)
    depth = np.full(tree.num_nodes, -1, np.int64)
    for k, level in enumerate(_walk(tree, boxes=False)):
        depth[level.ids] = k
    return depth


def _surface_areas(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Surface areas of boxes given by (3, m) corners."""
    e = np.maximum(hi - lo, 0.0)
    return 2.0 * (e[0] * e[1] + e[1] * e[2] + e[2] * e[0])


def depth_profile(
    tree: TreeArrays,
    *,
    traversal_cost: float | None = None,
    intersection_cost: float | None = None,
) -> list[DepthLevel]:
    """Profile a tree by depth (see :class:`DepthLevel` for the figures).

    Vectorised NumPy: one walk from the root, one step per level, each level's figures
    reduced from its nodes' arrays (a 1M-node tree takes a few tenths of a second).

    Arguments:
        tree: a :class:`~jaxrt.tree.TreeArrays` (or an :class:`~jaxrt.Accel`: its ``arrays``).
        traversal_cost: C_T of the SAH cost; default the builder's
            (``tree.stats.params["traversal_cost"]``).
        intersection_cost: C_I; default ``tree.stats.params["intersection_cost"]``.

    Returns:
        One :class:`DepthLevel` per depth, from the root (depth 0) to the deepest leaf. Nodes
        that the root does not reach are left out.

    Raises:
        SceneError: the arrays are not a tree (a child index outside them, a node reached
            twice), or a cost parameter is neither given nor in the tree's parameters.

    Example:
        >>> kd = jaxrt.build(jaxrt.scenes.get("balls", size_factor=2), "kd").arrays
        >>> prof = depth_profile(kd)
        >>> sum(level.nodes for level in prof) == kd.stats.nodes, len(prof) == kd.stats.depth + 1
        (True, True)
    """
    tree = _tree_arrays(tree)
    c_t, c_i = _sah_constants(tree, traversal_cost, intersection_cost)
    rows = _level_sums(tree)

    # Each level's term of the SAH cost, and its share.
    cost = [c_t * r.interior_area + c_i * r.leaf_ref_area for r in rows]
    total = float(sum(cost))

    def ratio(a, b):
        return float(a) / float(b) if b else math.nan

    return [
        DepthLevel(
            depth=k,
            nodes=r.nodes,
            interior=r.nodes - r.leaves,
            leaves=r.leaves,
            empty_leaves=r.empty,
            references=r.refs,
            mean_prims_per_leaf=ratio(r.refs, r.leaves),
            mean_prims_per_nonempty_leaf=ratio(r.refs, r.leaves - r.empty),
            max_prims_per_leaf=r.max_refs,
            interior_area=r.interior_area,
            leaf_ref_area=r.leaf_ref_area,
            sah_cost=cost[k],
            sah_share=cost[k] / total if total > 0 else 0.0,
        )
        for k, r in enumerate(rows)
    ]


def _sah_constants(
    tree: TreeArrays, traversal_cost: float | None, intersection_cost: float | None
) -> tuple[float, float]:
    """:func:`depth_profile`'s (C_T, C_I): the given ones, else the builder's parameters."""
    params = tree.stats.params or {}
    c_t = params.get("traversal_cost") if traversal_cost is None else traversal_cost
    c_i = params.get("intersection_cost") if intersection_cost is None else intersection_cost
    if c_t is None or c_i is None:
        raise SceneError(
            "the tree's parameters lack traversal_cost / intersection_cost: "
            "pass them to depth_profile()"
        )
    return c_t, c_i


class _LevelSums(NamedTuple):
    """One level's counts and areas (relative to the root's), from which :func:`depth_profile`
    makes its :class:`DepthLevel`."""

    nodes: int
    leaves: int
    empty: int  # empty leaves
    refs: int  # references in its leaves
    max_refs: int  # the most references in one of its leaves
    interior_area: float  # sum of its interior nodes' relative areas
    leaf_ref_area: float  # sum over its leaves of references x relative area


def _level_sums(tree: TreeArrays) -> list[_LevelSums]:
    """Per level, from the root down: the counts, and the areas relative to the root's (0 for
    a flat root box, as in TreeStats.sah_cost)."""
    axis = np.asarray(tree.axis)
    counts = np.asarray(tree.count, np.int64)
    rows = []
    root_sa = None
    for level in _walk(tree):
        sa = _surface_areas(level.lo, level.hi)
        if root_sa is None:
            root_sa = float(sa[0])
        rel = sa / root_sa if root_sa > 0 else np.zeros_like(sa)
        leaf = axis[level.ids] == LEAF
        count = counts[level.ids[leaf]]
        rows.append(
            _LevelSums(
                level.ids.size,
                int(leaf.sum()),
                int((count == 0).sum()),
                int(count.sum()),
                int(count.max(initial=0)),
                float(rel[~leaf].sum()),
                float((count * rel[leaf]).sum()),
            )
        )
    return rows


# ----------------------------------------------------------------------------------------------
# The table
# ----------------------------------------------------------------------------------------------
#: The table's columns per tree: (header, the cell of one level).
_COLUMNS = (
    ("nodes", lambda lv: f"{lv.nodes}"),
    ("leaves", lambda lv: f"{lv.leaves}"),
    ("empty", lambda lv: f"{lv.empty_leaves}"),
    ("prims/leaf", lambda lv: _num(lv.mean_prims_per_leaf)),
    ("prims/non-empty", lambda lv: _num(lv.mean_prims_per_nonempty_leaf)),
    ("max", lambda lv: f"{lv.max_prims_per_leaf}" if lv.leaves else "-"),
    ("SAH %", lambda lv: f"{100 * lv.sah_share:.1f}"),
)


def _num(x: float) -> str:
    return "-" if math.isnan(x) else f"{x:.2f}"


def _total(levels: Sequence[DepthLevel]) -> DepthLevel:
    """The whole tree as one row (the sums, the overall means and max)."""
    s = {
        f: sum(getattr(lv, f) for lv in levels)
        for f in (
            "nodes",
            "interior",
            "leaves",
            "empty_leaves",
            "references",
            "interior_area",
            "leaf_ref_area",
            "sah_cost",
            "sah_share",
        )
    }
    return DepthLevel(
        depth=-1,
        mean_prims_per_leaf=s["references"] / s["leaves"] if s["leaves"] else math.nan,
        mean_prims_per_nonempty_leaf=(
            s["references"] / (s["leaves"] - s["empty_leaves"])
            if s["leaves"] > s["empty_leaves"]
            else math.nan
        ),
        max_prims_per_leaf=max((lv.max_prims_per_leaf for lv in levels), default=0),
        **s,
    )


def format_depth_profiles(profiles: Mapping[str, Sequence[DepthLevel]]) -> str:
    """The depth profiles of several trees as one markdown table, side by side per depth.

    Per tree: nodes, leaves, empty leaves, mean primitives per leaf (all leaves, then non-empty
    ones), max primitives per leaf and the level's share of the SAH cost in percent; ``-`` where
    a level has no leaf, blank where the tree has no such level. The last row ("all") is the
    whole tree. The columns are padded, so the table also reads as plain text.

    Arguments:
        profiles: tree name (e.g. "bsp", "kd") -> its :func:`depth_profile`.

    Returns:
        The table, lines joined by newlines (no trailing newline).

    Example:
        >>> print(format_depth_profiles({"bsp": depth_profile(bsp), "kd": depth_profile(kd)}))
        ... # doctest: +SKIP
        | depth | bsp nodes | bsp leaves | ... | kd SAH % |
        |------:|----------:|-----------:| ... |---------:|
        |     0 |         1 |          0 | ... |      0.2 |
    """
    names = list(profiles)
    header = ["depth"] + [f"{name} {col}" for name in names for col, _ in _COLUMNS]
    by_depth = [{lv.depth: lv for lv in profiles[name]} for name in names]
    levels = max((len(profiles[name]) for name in names), default=0)
    rows = []
    for k in range(levels):
        row = [str(k)]
        for levels_of in by_depth:
            lv = levels_of.get(k)
            row += [cell(lv) if lv is not None else "" for _, cell in _COLUMNS]
        rows.append(row)
    rows.append(["all"] + [cell(_total(profiles[name])) for name in names for _, cell in _COLUMNS])

    # Right-aligned columns, as wide as their widest cell.
    widths = [max(len(r[j]) for r in [header, *rows]) for j in range(len(header))]

    def line(cells):
        return "| " + " | ".join(c.rjust(w) for c, w in zip(cells, widths, strict=True)) + " |"

    rule = "|" + "|".join("-" * (w + 1) + ":" for w in widths) + "|"
    return "\n".join([line(header), rule, *(line(r) for r in rows)])


# ----------------------------------------------------------------------------------------------
# The SAH's prediction against the work measured
# ----------------------------------------------------------------------------------------------
class SahDepth(NamedTuple):
    """One depth level: what the SAH predicts for a ray through the root box, and what the
    rays did (:func:`jaxrt.depth_visits.visits_by_depth`, per ray that entered the root box).

    Attributes:
        depth: the level (root = 0).
        predicted_interior: expected interior nodes visited at this level, ``sum SA(n) /
            SA(root)`` over its interior nodes (the SAH's chance that a ray crosses each).
        predicted_tests: expected tests, ``sum |l| SA(l) / SA(root)`` over its leaves.
        predicted: the level's SAH term, ``C_T * predicted_interior + C_I * predicted_tests``
            (:attr:`DepthLevel.sah_cost`).
        interior, tests: the measured means per ray.
        measured: ``C_T * interior + C_I * tests``, the level's work in the SAH's units.
    """

    depth: int
    predicted_interior: float
    predicted_tests: float
    predicted: float
    interior: float
    tests: float
    measured: float


def sah_against_measured(
    tree, visits, *, traversal_cost: float | None = None, intersection_cost: float | None = None
) -> list[SahDepth]:
    """A tree's SAH cost per depth as built, next to the work its rays did per depth.

    The SAH assumes rays that cross the root box and go on through everything (no hit
    stops them); the measured figures are per ray that entered the root box (the walk's
    visits at depth 0), so where hits end rays early, or rays are not spread evenly, the two
    part.

    Arguments:
        tree: a :class:`~jaxrt.tree.TreeArrays` or an :class:`~jaxrt.Accel`.
        visits: a :class:`~jaxrt.depth_visits.DepthVisits` of rays through this tree.
        traversal_cost, intersection_cost: C_T and C_I (default: the builder's).

    Returns:
        One :class:`SahDepth` per level.
    """
    tree = _tree_arrays(tree)
    c_t, c_i = _sah_constants(tree, traversal_cost, intersection_cost)
    levels = depth_profile(tree, traversal_cost=c_t, intersection_cost=c_i)
    entered = float(visits.interior[0] + visits.leaves[0]) if len(visits.interior) else 0.0
    per = 1.0 / entered if entered > 0 else 0.0
    out = []
    for lv in levels:
        k = lv.depth
        interior = float(visits.interior[k]) * per if k < len(visits.interior) else 0.0
        tests = float(visits.tests[k]) * per if k < len(visits.tests) else 0.0
        out.append(
            SahDepth(
                depth=k,
                predicted_interior=lv.interior_area,
                predicted_tests=lv.leaf_ref_area,
                predicted=lv.sah_cost,
                interior=interior,
                tests=tests,
                measured=c_t * interior + c_i * tests,
            )
        )
    return out


def pearson(x, y) -> float:
    """Pearson's correlation of two sequences (NaN for fewer than two points or no spread)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.size < 2 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return math.nan
    return float(np.corrcoef(x, y)[0, 1])


def format_sah_against_measured(rows: Mapping[str, Sequence[SahDepth]]) -> str:
    """Several trees' :func:`sah_against_measured` as tables, one per tree: per depth the
    predicted and measured cost, interior visits and tests; then the totals, and the
    correlation (Pearson's r) of predicted and measured cost over the tree's levels.
    The columns are padded, so the tables also read as plain text."""
    header = ["depth", "SAH cost", "measured", "SAH interior", "interior", "SAH tests", "tests"]
    blocks = []
    for name, rs in rows.items():
        body = [
            [str(r.depth)]
            + [
                f"{v:.2f}"
                for v in (
                    r.predicted,
                    r.measured,
                    r.predicted_interior,
                    r.interior,
                    r.predicted_tests,
                    r.tests,
                )
            ]
            for r in rs
        ]
        sums = {f: sum(getattr(r, f) for r in rs) for f in SahDepth._fields[1:]}
        body.append(
            ["all"]
            + [
                f"{sums[f]:.2f}"
                for f in (
                    "predicted",
                    "measured",
                    "predicted_interior",
                    "interior",
                    "predicted_tests",
                    "tests",
                )
            ]
        )
        r = pearson([x.predicted for x in rs], [x.measured for x in rs])
        widths = [max(len(c[j]) for c in [header, *body]) for j in range(len(header))]

        def line(cs, widths=widths):
            return "| " + " | ".join(c.rjust(w) for c, w in zip(cs, widths, strict=True)) + " |"

        rule = "|" + "|".join("-" * (w + 1) + ":" for w in widths) + "|"
        title = f"{name}: r = {_num(r)} over its levels"
        blocks.append("\n".join([title, line(header), rule, *(line(c) for c in body)]))
    return "\n\n".join(blocks)


# ----------------------------------------------------------------------------------------------
# The plot
# ----------------------------------------------------------------------------------------------
def _spans_decades(values, decades: float = 2.0) -> bool:
    """Whether the positive values span at least ``decades`` powers of ten (log axis)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v) & (v > 0)]
    return v.size > 1 and v.max() >= 10.0**decades * v.min()


class _PanelLine(NamedTuple):
    """One line per tree in a panel of :func:`plot_depth_profiles`: a :class:`DepthLevel`
    field, its line style and marker, and its legend label after the tree's name (None: the
    name alone)."""

    field: str
    style: str
    marker: str | None
    label: str | None


class _Panel(NamedTuple):
    """A panel of :func:`plot_depth_profiles`: its title, y label, whether it shows counts (a
    log axis when they span decades), and its lines per tree."""

    title: str
    ylabel: str
    counts: bool
    lines: tuple[_PanelLine, ...]


_PANELS = (
    _Panel(
        "nodes per depth",
        "count",
        True,
        (
            _PanelLine("nodes", "-", "o", "nodes"),
            _PanelLine("leaves", "--", None, "leaves"),
            _PanelLine("empty_leaves", ":", None, "empty leaves"),
        ),
    ),
    _Panel(
        "primitives per leaf",
        "references per leaf",
        True,
        (
            _PanelLine("mean_prims_per_nonempty_leaf", "-", "o", "mean (non-empty leaves)"),
            _PanelLine("max_prims_per_leaf", "--", None, "max"),
        ),
    ),
    _Panel(
        "share of the SAH cost",
        "% of the tree's SAH cost",
        False,
        (_PanelLine("sah_share", "-", "o", None),),
    ),
)


def _draw_panel(
    ax, panel: _Panel, profiles: Mapping[str, Sequence[DepthLevel]], colors: list[str]
) -> None:
    """One panel of :func:`plot_depth_profiles`: its lines for every tree, the log axis if
    its counts span decades (zero counts then left as gaps), titles, grid and legend."""
    lines = []
    for (name, levels), color in zip(profiles.items(), colors, strict=True):
        x = np.array([lv.depth for lv in levels])
        for field, style, marker, label in panel.lines:
            y = np.array([getattr(lv, field) for lv in levels], float)
            if field == "sah_share":
                y = 100.0 * y
            elif field == "max_prims_per_leaf":  # no max at a level without leaves
                y[np.array([lv.leaves for lv in levels]) == 0] = np.nan
            lines.append((x, y, style, marker, color, f"{name} {label}" if label else name))
    log = panel.counts and bool(lines) and _spans_decades(np.concatenate([y for _, y, *_ in lines]))
    for x, y, style, marker, color, label in lines:
        if log:
            y = np.where(y > 0, y, np.nan)  # zero counts: gaps, not -inf on a log axis
        ax.plot(x, y, linestyle=style, marker=marker, markersize=3, color=color, label=label)
    if log:
        ax.set_yscale("log")
    ax.set_title(panel.title)
    ax.set_xlabel("depth (root = 0)")
    ax.set_ylabel(panel.ylabel)
    ax.grid(True, alpha=0.3)
    if lines:
        ax.legend(fontsize="small")


def plot_depth_profiles(
    profiles: Mapping[str, Sequence[DepthLevel]], *, title: str | None = None
) -> Figure:
    """Plot depth profiles side by side: one line colour per tree, depth on the x axes.

    Three panels: (1) nodes, leaves (dashed) and empty leaves (dotted) per depth; (2) mean
    primitives per non-empty leaf (solid, markers) and max per leaf (dashed); (3) each level's
    share of the SAH cost, in percent (linear axis). The count panels' y axes are logarithmic
    when their positive values span two decades or more (the node counts of a large tree do);
    on a log axis, zero counts are left as gaps.

    Arguments:
        profiles: tree name -> its :func:`depth_profile`.
        title: the figure's title (default none).

    Returns:
        A :class:`matplotlib.figure.Figure` (made without pyplot: save it with ``savefig``, or
        show it in a notebook as the cell's value).

    Raises:
        JaxrtError: matplotlib is not installed.

    Example:
        >>> fig = plot_depth_profiles({"bsp": depth_profile(bsp), "kd": depth_profile(kd)})
        >>> fig.savefig("depth.png")  # doctest: +SKIP
    """
    from .heatmaps import _matplotlib

    mpl = _matplotlib("plot_depth_profiles()")
    fig = mpl.figure.Figure(figsize=(15, 4.5), layout="constrained")
    ax_nodes, ax_prims, ax_sah = fig.subplots(1, 3)
    colors = [f"C{i}" for i in range(len(profiles))]

    for ax, panel in zip((ax_nodes, ax_prims, ax_sah), _PANELS, strict=True):
        _draw_panel(ax, panel, profiles, colors)
    if title:
        fig.suptitle(title)
    return fig
