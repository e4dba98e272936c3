"""``glass``: the ships scene with a glass ball floating in front of the fleet, for refraction
(our own design: the paper's scenes have no transmissive surface).

The ball is NFF's glass: ``T`` 0.9 and index of refraction 1.5, a little ``Ks`` (0.1) for its
mirror image and highlights, no ``Kd``. It sits on the sea between the camera and the ships,
so that the picture shows the fleet upside down through it; its shadow on the sea is opaque,
as in Whitted's renderer (shadow rays do not pass through glass).
"""

from __future__ import annotations

import numpy as np

from ..scene import Materials, Scene
from ._ships import ships

#: The ball: centre (x, y, z) and radius, in the ships scene's units (the sea is z = 0).
BALL = (2.0, -18.0, 2.6, 3.0)
#: Its material, as an NFF ``f`` line's fields: colour, Kd, Ks, Shine, T, ior.
GLASS = {"color": (1.0, 1.0, 1.0), "kd": 0.0, "ks": 0.1, "shine": 30.0}
GLASS.update(transmittance=0.9, ior=1.5)


def glass() -> Scene:
    """The ships scene with a glass ball in front of the fleet (1 more sphere, 1 more
    material); the same camera (1024 x 1024) and lights."""
    base = ships()
    centre = np.reshape(BALL[:3], (3, 1))
    return base.replace(
        sph_center=np.concatenate([base.sph_center, centre], axis=1),
        sph_radius=np.concatenate([base.sph_radius, BALL[3:]]),
        sph_material=np.concatenate([base.sph_material, [base.materials.count]]),
        materials=Materials.concat([base.materials, Materials.single(**GLASS)]),
        name="glass",
    )
