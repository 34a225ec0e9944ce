"""Which of the project's packages import which: ``python tools/import_graph.py``.

Reads every module of the four packages as text (``ast``, nothing is imported or run) and
prints the graph between them, each edge with the places it comes from; exits 1 when an edge
breaks the rule below (``tests/test_import_direction.py`` runs the same check).

The rule (one direction, README "Layout"):
- ``xnect_client`` (the SDK) imports nothing of ours: it talks to the server over the wire;
- ``xnect_models`` (model sources, converters, the verified build) imports nothing of ours;
- ``xnect`` (the runtime, its CLI and the training of the paper's own networks) may import
  ``xnect_models`` (to build and load the models);
- ``xnect_bench`` (benchmarks, beside the library) may import any of them; nothing imports it.
"""

from __future__ import annotations

import ast
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {
    "xnect": ROOT / "service" / "xnect",
    "xnect_models": ROOT / "models" / "xnect_models",
    "xnect_client": ROOT / "client" / "xnect_client",
    "xnect_bench": ROOT / "bench" / "xnect_bench",
}
ALLOWED = {
    ("xnect", "xnect_models"),
    ("xnect_bench", "xnect"),
    ("xnect_bench", "xnect_models"),
    ("xnect_bench", "xnect_client"),
}


def imported_packages(path: Path) -> list[tuple[str, int]]:
    """The project packages one module imports (any depth: function-level imports count),
    with their line numbers."""
    tree = ast.parse(path.read_text(), str(path))
    out = []
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        for name in names:
            top = name.split(".")[0]
            if top in PACKAGES:
                out.append((top, node.lineno))
    return out


def graph() -> dict[tuple[str, str], list[str]]:
    """(importer, imported) → the places ("path:line") of every edge between packages."""
    edges: dict[tuple[str, str], list[str]] = defaultdict(list)
    for pkg, folder in PACKAGES.items():
        for path in sorted(folder.rglob("*.py")):
            for top, line in imported_packages(path):
                if top != pkg:
                    edges[(pkg, top)].append(f"{path.relative_to(ROOT)}:{line}")
    return dict(edges)


def violations(edges: dict[tuple[str, str], list[str]]) -> list[str]:
    """Edges against the rule, and pairs that import each other both ways."""
    bad = [f"{a} → {b} ({', '.join(places[:3])})" for (a, b), places in sorted(edges.items())
           if (a, b) not in ALLOWED]  # fmt: skip
    bad += [f"{a} ⇄ {b}" for (a, b) in edges if a < b and (b, a) in edges]
    return bad


def main() -> int:
    edges = graph()
    for (a, b), places in sorted(edges.items()):
        print(f"{a} → {b}  ({len(places)} imports, e.g. {places[0]})")
    bad = violations(edges)
    for v in bad:
        print(f"against the rule: {v}", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
