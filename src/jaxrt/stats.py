"""A render's traversal statistics, as one typed structure (what :attr:`RenderResult.stats` is).

Per ray kind (:class:`KindStats`): the (H, W) arrays of the traversal counters
(:class:`~jaxrt.traverse.Counters`: ``interior`` nodes visited, ``leaves`` entered, primitive
``tests``, loop ``iterations``) summed over the rays of that kind cast at each pixel, the
(H, W) ``rays`` count, and beside them, not mixed in, the packet-level counters
(:class:`PacketCounts`). The kinds (:class:`RenderStats`): ``primary``, ``reflections[k - 1]``
for reflection level k, ``refractions[k - 1]`` for refraction level k (only in scenes where
some material transmits), ``shadow`` (summed over lights and levels), ``shadow_per_light[i]``
(light i's shadow rays, all levels) and ``refraction_shadow[k - 1]`` (the shadow rays at the
hits of refraction level k, all lights). A level's rays are of the kind of the bounce that
made them: where glass splits paths, reflection level 2 holds the reflections of both the
reflected and the refracted rays of level 1, so a pixel may have several rays of a kind.

Example:
    >>> import jaxrt
    >>> scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1]], lights=[[5, 5, 5]])
    >>> st = jaxrt.render(scene, width=16, height=16, max_depth=1, stats=True).stats
    >>> st.primary.counters.tests.shape, int(st.primary.rays.sum())
    ((16, 16), 256)
    >>> [name for name in st.kinds()]
    ['primary', 'reflection1', 'shadow', 'shadow.light0']
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from .traverse import COUNTERS, Counters

__all__ = ["PacketCounts", "KindTotals", "KindStats", "RenderStats", "PER_RAY", "Distribution"]

#: What :meth:`KindStats.per_ray` summarises: the counters, and ``nodes`` (interior + leaves).
PER_RAY = ("nodes", *COUNTERS)


class Distribution(NamedTuple):
    """Mean, median, 99th percentile and maximum of a per-ray figure."""

    mean: float
    median: float
    p99: float
    max: float


class PacketCounts(NamedTuple):
    """Packet-level counters of one ray kind, summed over the frame.

    ``packets``: packets traced (per-ray tracing counts each ray as a packet); ``steps``: their
    loop iterations from load to finish; ``idle``: slot-iterations with no packet.
    """

    packets: int
    steps: int
    idle: int


class KindTotals(NamedTuple):
    """Frame totals of one ray kind's counters (the sums of its arrays) and its rays."""

    interior: int
    leaves: int
    tests: int
    iterations: int
    rays: int

    def per_ray(self) -> dict[str, float]:
        """Each counter's mean per ray (0 when no ray of the kind was cast)."""
        return {c: getattr(self, c) / self.rays if self.rays else 0.0 for c in COUNTERS}


assert KindTotals._fields[: len(COUNTERS)] == COUNTERS  # one list of counter names


@dataclasses.dataclass(frozen=True)
class KindStats:
    """Statistics of one ray kind.

    Attributes:
        counters: (H, W) int arrays, per pixel the counters summed over the kind's rays there.
        rays: (H, W) int array, the kind's rays cast at each pixel.
        packets: the packet-level counters (:class:`PacketCounts`).
    """

    counters: Counters
    rays: np.ndarray
    packets: PacketCounts

    @property
    def totals(self) -> KindTotals:
        """The sums of the arrays, as Python ints."""
        return KindTotals(
            *(int(a.sum(dtype=np.int64)) for a in self.counters), int(self.rays.sum(dtype=np.int64))
        )

    def per_ray(self) -> dict[str, Distribution]:
        """The distribution over the rays of nodes visited, leaves, tests and iterations per ray.

        Pixels are the samples: at each pixel with rays of this kind, its counts divided by its
        rays (exact per ray where a pixel has one ray of the kind, as primary rays and, in
        scenes without glass, reflected rays; otherwise the pixel's mean, as over a pixel's
        shadow rays to its lights), weighted by the pixel's rays for the mean. Zeros when no
        ray of the kind was cast.
        """
        cast = self.rays > 0
        n = self.rays[cast].astype(np.float64)
        values = {c: getattr(self.counters, c)[cast] for c in COUNTERS}
        values["nodes"] = values["interior"] + values["leaves"]
        out = {}
        for name in PER_RAY:
            if not n.size:
                out[name] = Distribution(0.0, 0.0, 0.0, 0.0)
                continue
            v = values[name] / n
            out[name] = Distribution(
                float(values[name].sum() / n.sum()),
                float(np.median(v)),
                float(np.percentile(v, 99)),
                float(v.max()),
            )
        return out

    def array(self, name: str) -> np.ndarray:
        """The (H, W) array of a counter or of ``"rays"`` by name (e.g. for heatmaps)."""
        if name == "rays":
            return self.rays
        if name not in COUNTERS:
            raise KeyError(f"unknown statistic {name!r}; choose one of {', '.join(COUNTERS)}, rays")
        return getattr(self.counters, name)


@dataclasses.dataclass(frozen=True)
class RenderStats:
    """All statistics of a render (see the module docstring).

    Attributes:
        primary: camera rays.
        reflections: one :class:`KindStats` per reflection level (``reflections[0]`` is level 1).
        shadow: shadow rays of every light and level.
        shadow_per_light: one :class:`KindStats` per light of the scene, in the scene's order.
        refractions: one :class:`KindStats` per refraction level (``refractions[0]`` is
            level 1); empty where no material of the scene transmits.
        refraction_shadow: per refraction level, the shadow rays of every light at its hits
            (part of ``shadow``); empty where no material transmits.
    """

    primary: KindStats
    reflections: tuple[KindStats, ...]
    shadow: KindStats
    shadow_per_light: tuple[KindStats, ...]
    refractions: tuple[KindStats, ...] = ()
    refraction_shadow: tuple[KindStats, ...] = ()

    def kinds(self, *, per_light: bool = True) -> dict[str, KindStats]:
        """The kinds by name: ``primary``, ``reflection1``.., ``refraction1``.., ``shadow``,
        ``shadow.refraction1``.. (the part of ``shadow`` cast at each refraction level's
        hits), and with ``per_light`` ``shadow.light0``.."""
        out = {"primary": self.primary}
        out.update({f"reflection{k + 1}": s for k, s in enumerate(self.reflections)})
        out.update({f"refraction{k + 1}": s for k, s in enumerate(self.refractions)})
        out["shadow"] = self.shadow
        out.update({f"shadow.refraction{k + 1}": s for k, s in enumerate(self.refraction_shadow)})
        if per_light:
            out.update({f"shadow.light{i}": s for i, s in enumerate(self.shadow_per_light)})
        return out

    @property
    def rays(self) -> int:
        """All rays cast: primary, reflected, refracted and shadow."""
        kinds = (self.primary, *self.reflections, *self.refractions, self.shadow)
        return sum(s.totals.rays for s in kinds)

    def channels(self) -> dict[str, np.ndarray]:
        """Every (H, W) array by an EXR channel name ``KIND.NAME`` (``primary.tests``,
        ``shadow.light0.rays``, ...), for ``write_image(..., channels=...)``."""
        return {
            f"{kind}.{name}": s.array(name)
            for kind, s in self.kinds().items()
            for name in (*COUNTERS, "rays")
        }
