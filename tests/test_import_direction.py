"""The packages depend one way (README "Layout"): an import against the rule, or two packages
importing each other, fails here. Same check as ``python tools/import_graph.py``."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("import_graph", ROOT / "tools" / "import_graph.py")
assert spec is not None and spec.loader is not None
graph = importlib.util.module_from_spec(spec)
spec.loader.exec_module(graph)


def test_no_import_against_the_direction() -> None:
    edges = graph.graph()
    assert graph.violations(edges) == []
    assert ("xnect", "xnect_models") in edges  # the runtime builds models: the one allowed way
    assert not any(a in ("xnect_client", "xnect_models") for a, _ in edges)
    assert not any(b == "xnect_bench" for _, b in edges)


def test_the_check_sees_imports_at_any_depth(tmp_path: Path) -> None:
    module = tmp_path / "m.py"
    module.write_text("import os\n\ndef f():\n    from xnect.skeleton import JOINT_NAMES\n"
                      "    import xnect_client.models\n")  # fmt: skip
    assert graph.imported_packages(module) == [("xnect", 4), ("xnect_client", 5)]
    bad = graph.violations({("xnect_models", "xnect"): ["x.py:1"], ("xnect", "xnect_models"): []})
    assert any("xnect_models → xnect" in v for v in bad) and any("⇄" in v for v in bad)


def test_the_graph_command_prints_and_passes() -> None:
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "import_graph.py")],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "xnect → xnect_models" in done.stdout and "xnect_bench → xnect" in done.stdout


def test_xnect_bench_is_a_plugin_of_the_cli() -> None:
    done = subprocess.run([sys.executable, "-m", "xnect.cli", "bench", "--help"],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert done.returncode == 0 and "usage: xnect bench" in done.stdout, done.stderr
