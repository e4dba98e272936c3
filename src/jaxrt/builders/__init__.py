"""Tree builders: level-at-a-time NumPy builds of midpoint BSP trees, SAH kd-trees and
binned-SAH bounding volume hierarchies, and the protocol that builders of one's own follow
(:mod:`jaxrt.builders.protocol`).

Each returns a :class:`jaxrt.tree.TreeArrays` whose ``stats`` is a complete
:class:`jaxrt.tree.TreeStats`. The machinery and conventions they share (float32 split values,
conservative classification, padded bounds, the SAH cost model) live in the private module
:mod:`jaxrt.builders._level`.
"""

from .bsp import BSP_DEFAULTS, build_bsp
from .bvh import BVH_DEFAULTS, build_bvh
from .kd import KD_DEFAULTS, build_kd
from .protocol import bvh_tree, check_bvh, check_split_tree, split_tree

__all__ = [
    "build_bsp",
    "build_kd",
    "build_bvh",
    "BSP_DEFAULTS",
    "KD_DEFAULTS",
    "BVH_DEFAULTS",
    "split_tree",
    "check_split_tree",
    "bvh_tree",
    "check_bvh",
]
