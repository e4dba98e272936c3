"""Tree builders: level-at-a-time NumPy builds of midpoint BSP trees and SAH kd-trees, and
the protocol that builders of one's own follow (:mod:`jaxrt.builders.protocol`).

Both return a :class:`jaxrt.tree.TreeArrays` whose ``stats`` is a complete
:class:`jaxrt.tree.TreeStats`. The machinery and conventions they share (float32 split values,
conservative classification, padded bounds, the SAH cost model) live in the private module
:mod:`jaxrt.builders._level`.
"""

from .bsp import BSP_DEFAULTS, build_bsp
from .kd import KD_DEFAULTS, build_kd
from .protocol import check_split_tree, split_tree

__all__ = ["build_bsp", "build_kd", "BSP_DEFAULTS", "KD_DEFAULTS", "split_tree", "check_split_tree"]
