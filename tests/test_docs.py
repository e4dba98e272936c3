"""The documents and the results folder agree: every `benchmarks/results/...` file the README,
docs/ and benchmarks/*.md cite exists, every file in benchmarks/results/ is cited by one of
them (git history keeps the rest), and no document points outside the repository."""

from __future__ import annotations

import itertools
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"

# `benchmarks/results/NAME`, where NAME may hold brace groups: `perf15-table2-{1,2}.{json,md}`.
CITED = re.compile(r"benchmarks/results/((?:[\w.\-]|\{[\w.\-,]+\})+)")
# benchmarks/*.md may link a result relative to themselves: `](results/scaling.png)`.
LINKED = re.compile(r"\]\(results/([\w.\-]+)\)")


def documents() -> list[Path]:
    docs = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    return docs + sorted((ROOT / "benchmarks").glob("*.md"))


def expand(name: str) -> list[str]:
    """`a-{1,2}.{json,md}` -> a-1.json, a-1.md, a-2.json, a-2.md."""
    parts = re.split(r"(\{[^}]*\})", name)
    choices = [p[1:-1].split(",") if p.startswith("{") else [p] for p in parts]
    return ["".join(c) for c in itertools.product(*choices)]


def citations(text: str, linked: bool) -> set[str]:
    names = {m.rstrip(".") for m in CITED.findall(text)}
    if linked:
        names |= set(LINKED.findall(text))
    return {n for name in names for n in expand(name)}


def all_citations() -> dict[str, set[str]]:
    """Cited result file name -> the documents citing it."""
    cited: dict[str, set[str]] = {}
    for doc in documents():
        for name in citations(doc.read_text(encoding="utf-8"), doc.parent.name == "benchmarks"):
            cited.setdefault(name, set()).add(str(doc.relative_to(ROOT)))
    return cited


def test_expand_braces():
    assert expand("a-{1,2}.{json,md}") == ["a-1.json", "a-1.md", "a-2.json", "a-2.md"]
    assert expand("plain.md") == ["plain.md"]
    text = "see `benchmarks/results/x-{1,2}.md` and benchmarks/results/y.json. ![p](results/z.png)"
    assert citations(text, linked=True) == {"x-1.md", "x-2.md", "y.json", "z.png"}
    assert citations(text, linked=False) == {"x-1.md", "x-2.md", "y.json"}


def test_every_cited_result_exists():
    missing = {
        name: sorted(docs)
        for name, docs in all_citations().items()
        if not (RESULTS / name).is_file()
    }
    assert not missing, f"cited but not in benchmarks/results/: {missing}"


def test_every_result_is_cited():
    cited = all_citations()
    files = sorted(p.relative_to(RESULTS).as_posix() for p in RESULTS.rglob("*") if p.is_file())
    uncited = [f for f in files if f not in cited]
    assert not uncited, (
        f"in benchmarks/results/ but cited by no document: {uncited} "
        "(cite them in benchmarks/history.md or RESULTS.md, or `git rm` them: git keeps them)"
    )


# The workplace folder beside the checkout that a user who clones the repository does not
# have (spelt in two parts so that this file does not name it itself).
OUTSIDE = "../" + "shared"


def test_no_document_points_outside_the_repository():
    bad = [str(d.relative_to(ROOT)) for d in documents() if OUTSIDE in d.read_text("utf-8")]
    assert not bad, f"documents referring to {OUTSIDE}: {bad}"
