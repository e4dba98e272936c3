"""Do rays slip through closed meshes? ``python -m benchmarks.watertight``.

Rays are aimed at every vertex and at float32 points of every edge of closed trimesh meshes
(an icosphere, a subdivided cube, a cone whose side is a fan of thin triangles, a cylinder,
a capsule, a torus, and a noisy sphere written to a PLY file and read back with
``jaxrt.load``), from inside, from outside and grazing, each kept only where it crosses
every face at its target (:func:`jaxrt.testing.edge_rays`). A ray that finds no hit by its
target (t = 1, :data:`jaxrt.testing.LEAK_TOLERANCE`) leaked. Every ray goes through KD and
BSP, for the closest hit and for any hit, rays one by one and in 64-ray packets, a sample of
them (:data:`BRUTE_FORCE_RAYS` per mesh) through brute force, and every ray through embreex
in its default mode (``pip install ".[bench]"``) for comparison.

``--per-edge`` sets the points per edge (4: about 1.1 M rays), ``--quick`` runs small meshes,
``--out DIR`` writes ``watertight.{md,json}``. ``--save-rays FILE`` writes the rays (npz) and
``--rays FILE`` reads them instead of making them, so that another version of jaxrt (its
``src`` first on ``PYTHONPATH``) traces the very same rays: that is how a before is measured.
The cost of the watertight test itself is measured by ``benchmarks.ab`` (its ``intersect``
and ``frame``), not here.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from . import common

#: (accel, any_hit, packet width) traced for every mesh; brute force has no packets.
MODES = [
    (accel, any_hit, width)
    for accel in ("kd", "bsp", "none")
    for any_hit in (False, True)
    for width in ((1, 64) if accel != "none" else (1,))
]
CASES = ("inside", "outside", "grazing")
LEAK_TOLERANCE = 1e-3  # as jaxrt.testing's (repeated: a jaxrt before it has none)
#: Brute force traces every k-th ray of a mesh, at most this many (each against every triangle).
BRUTE_FORCE_RAYS = 100_000


def meshes(quick: bool) -> dict:
    """The closed meshes by name, each with its inside-point function (None: its centroid)."""
    import trimesh

    k = 2 if quick else 1

    def torus_core(major):
        def inside(p):
            radial = p[:, :2] / np.linalg.norm(p[:, :2], axis=1, keepdims=True)
            return np.concatenate([radial * major, np.zeros((len(p), 1))], axis=1)

        return inside

    cube = trimesh.creation.box()
    for _ in range(4 // k):
        cube = cube.subdivide()
    out = {
        "icosphere": (trimesh.creation.icosphere(5 - 2 * (k - 1)), None),
        "cube": (cube, None),
        "cone (fan)": (trimesh.creation.cone(0.5, 1.0, sections=512 // k), None),
        "cylinder": (trimesh.creation.cylinder(0.5, 1.5, sections=256 // k), None),
        "capsule": (trimesh.creation.capsule(1.0, 0.5, count=[64 // k, 64 // k]), None),
        "torus": (
            trimesh.creation.torus(1.0, 0.3, major_sections=128 // k, minor_sections=64 // k),
            torus_core(1.0),
        ),
        "noisy sphere (PLY)": (_from_file(trimesh.creation.icosphere(4 - (k - 1))), None),
    }
    return out


def _from_file(mesh):
    """``mesh`` with its vertices pushed in and out, written to a PLY file and read back with
    ``jaxrt.load`` (the scene's triangles, as a trimesh mesh again)."""
    import trimesh

    import jaxrt

    rng = np.random.default_rng(5)
    v = mesh.vertices * (1.0 + 0.05 * rng.standard_normal((len(mesh.vertices), 1)))
    noisy = trimesh.Trimesh(v, mesh.faces, process=False)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "noisy.ply")
        noisy.export(path)
        scene = jaxrt.load(path)
    tri = np.asarray(scene.tri_vertices).transpose(2, 0, 1)
    return trimesh.Trimesh(tri.reshape(-1, 3), np.arange(tri.shape[0] * 3).reshape(-1, 3))


def make_rays(quick: bool, per_edge: int, names=None) -> dict:
    """The rays per mesh: name -> dict(triangles (T, 3, 3), origins, directions, case);
    ``names``: the meshes to make (default all)."""
    import trimesh

    from jaxrt.testing import edge_rays

    out = {}
    for name, (mesh, inside) in meshes(quick).items():
        if names is not None and name not in names:
            continue
        if not mesh.is_watertight:  # the file's mesh comes back as a triangle soup
            mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
        assert mesh.is_watertight and mesh.volume > 0, name
        r = edge_rays(mesh, inside=inside, per_edge=per_edge)
        out[name] = dict(
            triangles=np.asarray(mesh.triangles),
            origins=r.origins,
            directions=r.directions,
            case=r.case,
        )
    return out


def trace_jaxrt(rays: dict) -> dict:
    """Leaks per mode (``accel any_hit width``) and case for one mesh's rays."""
    import jaxrt

    scene = jaxrt.Scene.build(triangles=rays["triangles"], lights=[[0.0, 0.0, 10.0]])
    o, d, case = rays["origins"], rays["directions"], rays["case"]
    reach = 1.0 + LEAK_TOLERANCE
    out = {}
    trees = {}
    every = max(1, -(-len(o) // BRUTE_FORCE_RAYS))
    for accel, any_hit, width in MODES:
        tree = trees.setdefault(accel, jaxrt.build(scene, accel))
        kw = dict(packet_width=width) if accel != "none" else {}
        if accel == "none":  # (every ray against every triangle: a sample of the rays)
            o, d, case = (
                rays["origins"][::every],
                rays["directions"][::every],
                rays["case"][::every],
            )
        if any_hit:
            t_max = np.full(len(o), reach)
            got = jaxrt.intersect(tree, o, d, any_hit=True, t_max=t_max, **kw)
            leak = np.asarray(got.prim) < 0
        else:
            got = jaxrt.intersect(tree, o, d, **kw)
            leak = ~(np.asarray(got.t) <= reach)
        label = f"{accel} {'any' if any_hit else 'closest'} {width}"
        out[label] = dict(
            rays=int(len(o)), leaks=[int(leak[case == c].sum()) for c in range(len(CASES))]
        )
    return out


def trace_embree(rays: dict) -> list[int] | None:
    """embreex's leaks per case (closest hit, its default mode), or None without embreex."""
    from . import embree

    if not embree.available():
        return None
    from embreex import mesh_construction, rtcore_scene

    es = rtcore_scene.EmbreeScene()
    mesh_construction.TriangleMesh(es, np.ascontiguousarray(rays["triangles"], np.float32))
    o = np.ascontiguousarray(rays["origins"], np.float32)
    d = np.ascontiguousarray(rays["directions"], np.float32)
    res = es.run(o, d, output=1)
    t = np.where(np.asarray(res["geomID"]) >= 0, np.asarray(res["tfar"], np.float64), np.inf)
    leak = ~(t <= 1.0 + LEAK_TOLERANCE)
    return [int(leak[rays["case"] == c].sum()) for c in range(len(CASES))]


def measure(rays_by_mesh: dict) -> list[dict]:
    results = []
    for name, rays in rays_by_mesh.items():
        start = time.perf_counter()
        jax_leaks = trace_jaxrt(rays)
        results.append(
            dict(
                mesh=name,
                triangles=int(len(rays["triangles"])),
                rays=[int((rays["case"] == c).sum()) for c in range(len(CASES))],
                jaxrt=jax_leaks,
                embreex=trace_embree(rays),
                seconds=time.perf_counter() - start,
            )
        )
        print(f"{name}: {results[-1]['rays']} rays, {results[-1]['seconds']:.1f} s", flush=True)
    return results


def markdown(results: list[dict]) -> str:
    """Per mesh and case: the rays, the most leaks of any jaxrt mode, embreex's leaks; then
    each jaxrt mode's total."""
    rows = []
    for r in results:
        for c, case in enumerate(CASES):
            worst = max(v["leaks"][c] for v in r["jaxrt"].values())
            emb = "-" if r["embreex"] is None else f"{r['embreex'][c]:,}"
            rows.append([r["mesh"], case, f"{r['rays'][c]:,}", f"{worst:,}", emb])
    total = sum(sum(r["rays"]) for r in results)
    worst_all = sum(max(sum(v["leaks"]) for v in r["jaxrt"].values()) for r in results)
    emb_all = (
        "-"
        if any(r["embreex"] is None for r in results)
        else f"{sum(sum(r['embreex']) for r in results):,}"
    )
    rows.append(["**all**", "", f"**{total:,}**", f"**{worst_all:,}**", f"**{emb_all}**"])
    head = ["mesh", "rays", "count", "jaxrt leaks (worst mode)", "embreex leaks"]
    text = common.md_table(head, rows)
    modes = list(results[0]["jaxrt"])
    per_mode = [
        [
            m,
            f"{sum(r['jaxrt'][m]['rays'] for r in results):,}",
            f"{sum(sum(r['jaxrt'][m]['leaks']) for r in results):,}",
        ]
        for m in modes
    ]
    head = ["jaxrt mode (accel, query, width)", "rays", "leaks"]
    return text + "\n\n" + common.md_table(head, per_mode)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-edge", type=int, default=4, help="points per edge")
    ap.add_argument("--quick", action="store_true", help="small meshes, 1 point per edge")
    ap.add_argument("--meshes", default=None, help="comma-separated mesh names (default all)")
    ap.add_argument("--rays", default=None, help="read the rays from this npz file")
    ap.add_argument("--save-rays", default=None, help="write the rays to this npz file")
    ap.add_argument("--out", default=None, help="write watertight.{md,json} here")
    args = ap.parse_args(argv)
    if args.quick:
        args.per_edge = 1
    if args.rays:
        with np.load(args.rays, allow_pickle=False) as z:
            names = [str(n) for n in z["names"]]
            rays = {n: {k: z[f"{i}/{k}"] for k in _FIELDS} for i, n in enumerate(names)}
    else:
        rays = make_rays(args.quick, args.per_edge, args.meshes and args.meshes.split(","))
    if args.save_rays:
        flat = {f"{i}/{k}": v[k] for i, v in enumerate(rays.values()) for k in _FIELDS}
        np.savez_compressed(args.save_rays, names=np.array(list(rays)), **flat)
    results = measure(rays)
    import jaxrt

    text = "\n".join(common.header_lines(common.machine_info()))
    traced = common.src_commit(os.path.dirname(os.path.dirname(jaxrt.__file__)))
    text += f"\n\nThe jaxrt traced: commit {traced or 'unknown'}.\n\n"
    text += markdown(results)
    print(text)
    if args.out:
        common.write_outputs(args.out, "watertight", text, dict(results=results))
    return 0


_FIELDS = ("triangles", "origins", "directions", "case")

if __name__ == "__main__":
    import sys

    sys.exit(main())
