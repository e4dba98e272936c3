"""Heatmaps of a render's traversal counters: where in the image the tree does its work.

Each traversal counter (:data:`~jaxrt.traverse.COUNTERS`: ``interior`` nodes visited,
``leaves`` entered, primitive ``tests``, loop ``iterations``) and the ``rays`` count is an
(H, W) array per ray kind of :class:`~jaxrt.stats.RenderStats` (``primary``, ``reflection1``..,
``shadow``, ``shadow.light0``..). :func:`heatmap` draws one as a figure with a labelled colour
bar, :func:`compare_heatmaps` puts several accelerators (BSP, KD, BVH) side by side on one shared
colour scale beside the rendered image, and :func:`save_heatmaps` writes a PNG per counter per
kind.

matplotlib is optional (``pip install 'jaxrt[plot]'``): it is imported inside the functions,
and figures are made as :class:`matplotlib.figure.Figure` directly, without pyplot, so no GUI
backend is chosen or needed (``fig.savefig`` writes files; a notebook shows the figure as the
cell's value). Without matplotlib the functions raise :class:`~jaxrt.errors.JaxrtError`.

Example:
    >>> import jaxrt
    >>> from jaxrt.heatmaps import compare_heatmaps, heatmap
    >>> scene = jaxrt.scenes.get("balls", size_factor=2)
    >>> size = dict(width=64, height=64)
    >>> runs = {k: jaxrt.render(scene, accel=k, stats=True, **size) for k in ("bsp", "kd")}
    >>> heatmap(runs["kd"], "tests").savefig("kd_tests.png")  # doctest: +SKIP
    >>> compare_heatmaps(runs, "tests").savefig("bsp_vs_kd.png")  # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from jaxtyping import Float, Num

from .errors import JaxrtError, SceneError
from .stats import KindStats, RenderStats
from .traverse import COUNTERS

if TYPE_CHECKING:  # matplotlib is optional: imported inside the functions only
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["STATISTICS", "MEANINGS", "heatmap", "compare_heatmaps", "save_heatmaps"]

#: The statistics a heatmap can show: the traversal counters and ``rays``.
STATISTICS = (*COUNTERS, "rays")

#: What each statistic counts (the colour bar's label, before "per pixel").
MEANINGS = {
    "interior": "interior nodes visited",
    "leaves": "leaves entered",
    "tests": "primitive tests",
    "iterations": "traversal loop iterations",
    "rays": "rays cast",
}
assert set(MEANINGS) == set(STATISTICS)

_CMAP = "inferno"


def _matplotlib(what: str):
    """matplotlib with its ``figure`` and ``colors`` modules loaded, or a JaxrtError saying how
    to install it."""
    try:
        import matplotlib.colors
        import matplotlib.figure
    except ImportError as e:
        raise JaxrtError(f"{what} needs matplotlib: pip install 'jaxrt[plot]'") from e
    return matplotlib


# ----------------------------------------------------------------------------------------------
# The statistics' sources: RenderStats, a RenderResult, a KindStats, the legacy dict, an array
# ----------------------------------------------------------------------------------------------
def _stats_of(source: Any) -> Any:
    """A render result's statistics (anything with ``.stats``), else the source itself."""
    if isinstance(source, (RenderStats, KindStats, np.ndarray)):
        return source
    if hasattr(source, "stats") and source.stats is None:
        from .errors import SceneError

        raise SceneError("this render has no statistics: render with stats=True")
    return getattr(source, "stats", source)


def _kind_names(stats: Any) -> list[str]:
    """The ray kinds a statistics source holds, in order."""
    if isinstance(stats, RenderStats):
        return list(stats.kinds())
    if isinstance(stats, Mapping):  # the dict form: kind -> {counter: array}, plus totals
        return [k for k, v in stats.items() if isinstance(v, Mapping) and k != "totals"]
    raise SceneError(f"expected RenderStats or a render result, got {type(stats).__name__}")


def _check_counter(counter: str) -> None:
    if counter not in STATISTICS:
        raise SceneError(f"unknown statistic {counter!r}; choose one of {', '.join(STATISTICS)}")


def _array(source: Any, counter: str, kind: str) -> tuple[np.ndarray, bool]:
    """The (H, W) array of ``counter`` for ``kind``, and whether it came from statistics (True)
    or was given as an array (False)."""
    _check_counter(counter)
    stats = _stats_of(source)
    if isinstance(stats, (RenderStats, Mapping)):
        names = _kind_names(stats)
        if kind not in names:
            raise SceneError(
                f"no ray kind {kind!r} in these statistics; they hold {', '.join(names)}"
            )
        stats = stats.kinds()[kind] if isinstance(stats, RenderStats) else stats[kind]
        if isinstance(stats, Mapping):
            return np.asarray(stats[counter]), True
    if isinstance(stats, KindStats):
        return np.asarray(stats.array(counter)), True
    a = np.asarray(stats)
    if a.ndim != 2 or not np.issubdtype(a.dtype, np.number):
        raise SceneError(
            f"a heatmap needs an (H, W) array of numbers, got shape {a.shape} of {a.dtype}"
        )
    return a, False


def _per_ray(source: Any, counter: str, kind: str) -> float | None:
    """The counter's mean per ray of the kind, when the source is statistics with rays."""
    if counter == "rays":
        return None
    try:
        rays, _ = _array(source, "rays", kind)
        values, _ = _array(source, counter, kind)
    except SceneError:
        return None
    n = int(rays.sum(dtype=np.int64))
    return float(values.sum(dtype=np.float64)) / n if n else None


def _label(counter: str, kind: str | None, log: bool) -> str:
    """The colour bar's label: what is counted, per pixel; the kind and scale on a 2nd line."""
    notes = [f"{kind} rays"] if kind is not None else []
    notes += ["log scale"] if log else []
    return f"{MEANINGS[counter]} per pixel" + (f"\n({', '.join(notes)})" if notes else "")


# ----------------------------------------------------------------------------------------------
# Drawing
# ----------------------------------------------------------------------------------------------
def _figsize(shape: tuple[int, int], panels: int = 1, colorbar: bool = True) -> tuple[float, float]:
    """A figure size that keeps the pixels square: about 3.2 inches high per panel row."""
    h, w = max(shape[0], 1), max(shape[1], 1)
    height = 3.2
    width = panels * height * w / h + (1.2 if colorbar else 0.2)
    return (min(width, 24.0), height + 0.5)


def _draw(mpl, ax: Axes, a: np.ndarray, *, vmax: float, log: bool):
    """Draw an (H, W) array into ``ax`` on the scale 0..vmax (log: 1..vmax, 0 drawn as 1);
    returns the AxesImage."""
    if log:
        norm = mpl.colors.LogNorm(vmin=1.0, vmax=max(vmax, 1.0))
        a = np.maximum(a, 1)
    else:
        norm = mpl.colors.Normalize(vmin=0.0, vmax=vmax)
    im = ax.imshow(a, cmap=_CMAP, norm=norm, interpolation="nearest", origin="upper")
    ax.set_xticks([])
    ax.set_yticks([])
    return im


def _scale_max(arrays, vmax: float | None, percentile: float | None) -> float:
    """The top of a colour scale: ``vmax``, else the ``percentile`` of all the arrays' pixels
    pooled, else their max (at least 1, so an all-zero map still has a scale)."""
    if vmax is not None:
        return float(vmax)
    pooled = np.concatenate([np.ravel(a) for a in arrays]) if arrays else np.zeros(1)
    if pooled.size == 0:
        return 1.0
    top = np.percentile(pooled, percentile) if percentile is not None else pooled.max()
    return max(float(top), 1.0)


def _extend(arrays, vmax: float) -> str:
    """``"max"`` (an arrow on the colour bar) when some pixel lies above the scale."""
    return "max" if any(a.size and a.max() > vmax for a in arrays) else "neither"


def _display_image(image) -> np.ndarray:
    """A rendered image ready for ``imshow``: uint8 as given, float linear RGB sRGB-encoded."""
    img = np.asarray(image)
    if img.dtype == np.uint8:
        return img
    try:
        from .io.image import srgb_encode
    except ImportError:  # older layouts: a plain display gamma
        return np.clip(np.asarray(img, np.float64), 0.0, 1.0) ** (1 / 2.2)
    return np.asarray(srgb_encode(img))


def heatmap(
    stats_or_array: RenderStats | KindStats | Num[np.ndarray, "H W"] | Any,
    counter: str = "tests",
    kind: str = "primary",
    *,
    ax: Axes | None = None,
    vmax: float | None = None,
    title: str | None = None,
    log: bool = False,
) -> Figure:
    """A heatmap of one counter with a labelled colour bar ("<meaning> per pixel").

    Arguments:
        stats_or_array: a :class:`~jaxrt.stats.RenderStats`, a render result (anything with
            ``.stats``), one kind's :class:`~jaxrt.stats.KindStats`, or an (H, W) array.
        counter: one of :data:`STATISTICS` (``interior``, ``leaves``, ``tests``,
            ``iterations``, ``rays``). For an array it only names the colour bar.
        kind: a ray kind of ``RenderStats.kinds()`` (``primary``, ``reflection1``, ``shadow``,
            ``shadow.light0``, ...); ignored for a KindStats or an array.
        ax: draw into these axes (the colour bar goes beside them, in their figure); default
            a new figure.
        vmax: the top of the colour scale; default the array's max (at least 1). Pixels above
            it show the top colour and the colour bar gets an arrow.
        title: the axes' title; default ``"<kind> <counter>"`` with the mean per ray.
        log: logarithmic colour scale from 1 to vmax (pixels with 0 are drawn as 1).

    Returns:
        The :class:`matplotlib.figure.Figure` (``ax``'s figure when ``ax`` is given): the
        heatmap's axes and its colour bar's.

    Raises:
        JaxrtError: matplotlib is not installed.
        SceneError: an unknown counter or kind, or an array that is not 2-D.

    Example:
        >>> fig = heatmap(result.stats, "tests", "shadow", log=True)  # doctest: +SKIP
        >>> fig.savefig("shadow_tests.png")  # doctest: +SKIP
    """
    mpl = _matplotlib("heatmap()")
    a, from_stats = _array(stats_or_array, counter, kind)
    if ax is None:
        fig = mpl.figure.Figure(figsize=_figsize(a.shape), layout="constrained")
        ax = fig.add_subplot()
    else:
        fig = ax.figure
    top = _scale_max([a], vmax, None)
    im = _draw(mpl, ax, a, vmax=top, log=log)
    shown_kind = (
        kind if from_stats and not isinstance(_stats_of(stats_or_array), KindStats) else None
    )
    fig.colorbar(im, ax=ax, label=_label(counter, shown_kind, log), extend=_extend([a], top))
    if title is None:
        title = " ".join(x for x in (shown_kind, counter) if x)
        per_ray = _per_ray(stats_or_array, counter, kind) if from_stats else None
        if per_ray is not None:
            title += f": {per_ray:.3g} per ray"
    ax.set_title(title)
    return fig


def compare_heatmaps(
    results: Mapping[str, Any],
    counter: str = "tests",
    kind: str = "primary",
    images: Float[np.ndarray, "H W 3"] | Mapping[str, Any] | bool | None = None,
    *,
    vmax: float | None = None,
    percentile: float | None = None,
    log: bool = False,
    title: str | None = None,
) -> Figure:
    """Several accelerators' heatmaps of one counter side by side, on ONE shared colour scale,
    beside the rendered image: where the trees differ shows at a glance.

    The shared scale's top is, by default, the exact max over all the panels' pixels, so no
    pixel is clipped and equal colours mean equal counts; ``percentile`` (e.g. 99.5) takes that
    percentile of all panels' pixels pooled instead (robust to a few hot pixels, which then show
    the top colour; the colour bar gets an arrow).

    Arguments:
        results: accelerator name (e.g. "bsp", "kd") -> its render result (``.stats`` and
            ``.image``) or its :class:`~jaxrt.stats.RenderStats` (or an (H, W) array).
        counter: one of :data:`STATISTICS`.
        kind: the ray kind (see :func:`heatmap`).
        images: the picture shown left of the heatmaps: None (default) the ``.image`` of the
            first result that has one (all accelerators render the same picture); an (H, W, 3)
            image (float linear RGB, sRGB-encoded for display, or uint8 as is); a mapping
            label -> image for several; False for none.
        vmax: the shared scale's top, overriding the two rules above.
        percentile: take the top as this percentile (0..100) of the pooled pixels.
        log: logarithmic shared scale from 1 to the top.
        title: the figure's title; default names the counter, the kind and the scale.

    Returns:
        A :class:`matplotlib.figure.Figure`: the image axes, one heatmap axes per result (in
        the mapping's order) and one colour bar shared by the heatmaps.

    Raises:
        JaxrtError: matplotlib is not installed.
        SceneError: no results, an unknown counter or kind.

    Example:
        >>> kinds = ("bsp", "kd")
        >>> runs = {k: jaxrt.render(scene, accel=k, stats=True) for k in kinds}  # doctest: +SKIP
        >>> compare_heatmaps(runs, "tests", percentile=99.5).savefig("cmp.png")  # doctest: +SKIP
    """
    mpl = _matplotlib("compare_heatmaps()")
    if not results:
        raise SceneError("compare_heatmaps() needs at least one result")
    arrays = {name: _array(r, counter, kind) for name, r in results.items()}
    from_stats = all(s for _, s in arrays.values())
    arrays = {name: a for name, (a, _) in arrays.items()}

    shown = _images_beside(results, images)
    top = _scale_max(list(arrays.values()), vmax, percentile)
    shape = next(iter(arrays.values())).shape
    fig = mpl.figure.Figure(figsize=_figsize(shape, len(shown) + len(arrays)), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(shown) + len(arrays), squeeze=False)[0])
    _draw_images(axes, shown)
    heat_axes = list(axes[len(shown) :])
    im = None
    for ax, (name, a) in zip(heat_axes, arrays.items(), strict=True):
        im = _draw(mpl, ax, a, vmax=top, log=log)
        per_ray = _per_ray(results[name], counter, kind) if from_stats else None
        ax.set_title(f"{name}: {per_ray:.3g} per ray" if per_ray is not None else name)
    fig.colorbar(
        im,
        ax=heat_axes,
        label=_label(counter, kind if from_stats else None, log),
        extend=_extend(list(arrays.values()), top),
    )
    if title is None:
        what = f"{kind} {counter}" if from_stats else counter
        title = f"{what}: one shared scale ({_scale_rule(top, vmax, percentile)})"
    fig.suptitle(title)
    return fig


def _images_beside(results: Mapping[str, Any], images) -> dict[str, Any]:
    """:func:`compare_heatmaps`' pictures left of the heatmaps, label -> image: see its
    ``images`` argument."""
    if images is None or images is True:
        found = [r.image for r in results.values() if getattr(r, "image", None) is not None]
        return {"image": found[0]} if found else {}
    if images is False:
        return {}
    if isinstance(images, Mapping):
        return dict(images)
    return {"image": images}


def _draw_images(axes, shown: Mapping[str, Any]) -> None:
    """Each picture of ``shown`` (label -> image) on the next axes, without ticks, titled."""
    for ax, (label, img) in zip(axes, shown.items(), strict=False):
        ax.imshow(_display_image(img), interpolation="nearest")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(label)


def _scale_rule(top: float, vmax: float | None, percentile: float | None) -> str:
    """Which rule set a shared scale's ``top``, for a title: a given max, a percentile or the
    max (see :func:`compare_heatmaps`)."""
    if vmax is not None:
        return f"given max {top:.4g}"
    if percentile is not None:
        return f"p{percentile:g} = {top:.4g}"
    return f"max {top:.4g}"


def save_heatmaps(
    stats: RenderStats | Any,
    folder: str | Path,
    prefix: str = "",
    *,
    counters: tuple[str, ...] = STATISTICS,
    kinds: tuple[str, ...] | None = None,
    log: bool = False,
    dpi: int = 100,
) -> list[Path]:
    """Write one heatmap PNG per counter per ray kind: ``<prefix>.<kind>.<counter>.png``.

    Arguments:
        stats: a :class:`~jaxrt.stats.RenderStats` or a render result (``.stats``).
        folder: the output folder (created if missing).
        prefix: the file names' first part, e.g. the accelerator ("kd" gives
            ``kd.primary.tests.png``, ``kd.shadow.light0.rays.png``); "" for none.
        counters: the statistics to draw (default all of :data:`STATISTICS`).
        kinds: the ray kinds (default all of ``stats.kinds()``, per light included).
        log: logarithmic colour scales.
        dpi: the PNGs' resolution (dots per inch of the figure, about 3.7 inches high).

    Returns:
        The paths written, kind by kind, counter by counter.

    Raises:
        JaxrtError: matplotlib is not installed.
        SceneError: an unknown counter or kind.

    Example:
        >>> save_heatmaps(result, "out/heatmaps", "kd")[0]  # doctest: +SKIP
        PosixPath('out/heatmaps/kd.primary.interior.png')
    """
    _matplotlib("save_heatmaps()")
    source = _stats_of(stats)
    kinds = tuple(_kind_names(source)) if kinds is None else tuple(kinds)
    for c in counters:
        _check_counter(c)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for kind in kinds:
        for counter in counters:
            fig = heatmap(source, counter, kind, log=log)
            path = folder / ".".join(x for x in (prefix, kind, counter, "png") if x)
            fig.savefig(path, dpi=dpi)
            written.append(path)
    return written
