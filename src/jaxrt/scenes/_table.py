"""The paper's Table 1 (test scenes) next to the counts our generators produce."""

from __future__ import annotations

__all__ = ["PAPER_TABLE1", "table1", "format_table1"]

#: The paper's Table 1: scene -> (triangles, spheres, lights).
PAPER_TABLE1 = {
    "ships": (1004, 13, 2),
    "tree": (180182, 0, 7),
    "balls": (2, 597871, 3),
}


def table1() -> list[dict]:
    """Generate the three paper scenes at the paper's sizes and count their primitives.

    Returns:
        One dict per scene, in the paper's order, with keys ``scene``, ``triangles``,
        ``spheres``, ``lights`` (ours), ``paper_triangles``, ``paper_spheres``,
        ``paper_lights`` and ``match`` (all three equal). Takes about a second.
    """
    from . import get

    rows = []
    for name, (pt, ps, pl) in PAPER_TABLE1.items():
        scene = get(name)
        row = {
            "scene": name,
            "triangles": scene.num_triangles,
            "spheres": scene.num_spheres,
            "lights": scene.num_lights,
            "paper_triangles": pt,
            "paper_spheres": ps,
            "paper_lights": pl,
        }
        row["match"] = (row["triangles"], row["spheres"], row["lights"]) == (pt, ps, pl)
        rows.append(row)
    return rows


def format_table1(rows: list[dict] | None = None) -> str:
    """Table 1 as a markdown table: our counts and the paper's, per scene."""
    rows = table1() if rows is None else rows
    lines = [
        "| scene | triangles | spheres | lights "
        "| paper triangles | paper spheres | paper lights | match |",
        "|---|---:|---:|---:|---:|---:|---:|:---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['scene']} | {r['triangles']} | {r['spheres']} | {r['lights']} | "
            f"{r['paper_triangles']} | {r['paper_spheres']} | {r['paper_lights']} | "
            f"{'yes' if r['match'] else 'NO'} |"
        )
    return "\n".join(lines)
