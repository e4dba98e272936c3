"""Render the paper's three scenes and the glass scene (KD, 1024x1024) for the README.

    python docs/render_images.py [--size 1024] [--out docs/images]

Each image is rendered at full size, then stored as a 512x512 JPEG (quality 88) so that the
committed pictures stay small; the EXR of the full render can be kept with --exr.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image

import jaxrt
from jaxrt.io.image import srgb_encode


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=1024)
    p.add_argument("--out", default="docs/images")
    p.add_argument("--scenes", nargs="+", default=["ships", "tree", "balls", "glass"])
    p.add_argument("--exr", action="store_true", help="also write the full-size EXR")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in args.scenes:
        scene = jaxrt.scenes.get(name)
        result = jaxrt.render(scene, accel="kd", width=args.size, height=args.size)
        if args.exr:
            jaxrt.write_image(out / f"{name}.exr", result.image)
        rgb = (np.clip(srgb_encode(np.clip(result.image, 0, 1)), 0, 1) * 255 + 0.5).astype(np.uint8)
        Image.fromarray(rgb).resize((512, 512), Image.LANCZOS).save(out / f"{name}.jpg", quality=88)
        print(
            name,
            json.dumps({"size": args.size, "timings": result.timings, "rays": result.rays}),
        )


if __name__ == "__main__":
    main()
