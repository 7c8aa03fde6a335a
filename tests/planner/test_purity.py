"""planner/ is pure: no printing, file I/O or global RNG.

Which modules the planner may import (no transport, vehicle, concurrency, clock) is the
import-linter contract in pyproject.toml (`tools/layers.sh`). What an import contract cannot
see, calls, is scanned here with ``ast`` (nothing is imported), so a violation in any module
fails with the file and line.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PLANNER = Path(__file__).resolve().parents[2] / "planner"
FILES = sorted(PLANNER.glob("*.py"))

FORBIDDEN_CALLS = {"print", "open", "input", "breakpoint"}
# numpy's global-RNG entry points (np.random.default_rng(seed) is the allowed way)
GLOBAL_RNG = {
    "seed",
    "rand",
    "randn",
    "randint",
    "random",
    "normal",
    "uniform",
    "choice",
    "shuffle",
    "permutation",
    "random_sample",
}


def _violations(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    out: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Name) and f.id in FORBIDDEN_CALLS:
                out.append(f"{path.name}:{node.lineno} calls {f.id}()")
            if (
                isinstance(f, ast.Attribute)
                and f.attr in GLOBAL_RNG
                and isinstance(f.value, ast.Attribute)
                and f.value.attr == "random"
                and isinstance(f.value.value, ast.Name)
                and f.value.value.id in {"np", "numpy"}
            ):
                out.append(f"{path.name}:{node.lineno} uses the global RNG np.random.{f.attr}")
    return out


def test_planner_has_modules_to_check():
    names = {p.name for p in FILES}
    assert {"geometry.py", "cloud.py", "prediction.py"} <= names


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_planner_module_is_pure(path: Path):
    assert _violations(path) == []


def test_the_scanner_catches_violations(tmp_path: Path):
    bad = tmp_path / "bad.py"
    bad.write_text(
        "import numpy as np\ndef f():\n    print(1)\n    open('x')\n    return np.random.rand(3)\n"
    )
    found = _violations(bad)
    assert any("calls print()" in v for v in found)
    assert any("calls open()" in v for v in found)
    assert any("global RNG" in v for v in found)
