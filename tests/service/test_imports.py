"""The product never depends on the simulator: no module of service/ imports sim/."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

SERVICE = Path(__file__).resolve().parents[2] / "service"


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            # relative imports keep their dots: "..sim.x" leaves service/ for sim/
            names.add("." * node.level + node.module)
    return names


def test_no_service_module_imports_sim() -> None:
    files = sorted(SERVICE.glob("*.py"))
    assert len(files) >= 10
    offenders = {f.name: sorted(n for n in _imports(f) if (n.startswith("..") and n.lstrip(".").split(".")[0] == "sim") or n.startswith("darhp.sim"))
                 for f in files}
    assert not {k: v for k, v in offenders.items() if v}


def test_importing_the_service_loads_no_sim_module() -> None:
    code = ("import sys, darhp.service.run, darhp.service.bench; "
            "print(sorted(m for m in sys.modules if m == 'darhp.sim' or m.startswith('darhp.sim.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=SERVICE.parent)
    assert out.stdout.strip() == "[]"
