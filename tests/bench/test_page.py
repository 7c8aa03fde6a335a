"""The benchmarks page is written from the bench JSON and checked against it."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from darhp.bench import page


def _args(d: Path, out: Path, check: bool) -> argparse.Namespace:
    return argparse.Namespace(dir=d, out=out, check=check)


def test_page_has_each_run_its_table_and_every_scalar(tmp_path: Path):
    d = tmp_path / "bench"
    d.mkdir()
    (d / "b.json").write_text(
        json.dumps(
            {
                "command": "darhp bench replan --json",
                "table": {
                    "columns": ["points", "total ms"],
                    "rows": [[200000, 5.83], [1000000, 7.1]],
                },
                "sizes": [{"points": 200000, "stages_ms": {"qp": {"median": 0.41}}}],
                "load_average": [1.2, 1.1, 1.0],
                "samples": list(range(50)),
            }
        )
    )
    (d / "a.json").write_text(json.dumps({"latency_ms": 0.03, "ok": True}))
    text = page.render(sorted(d.glob("*.json")))
    assert text.index("## a") < text.index("## b")  # name order
    assert "Command: `darhp bench replan --json`" in text
    assert "| points | total ms |" in text and "| 200000 | 5.83 |" in text
    assert "| `sizes[0].stages_ms.qp.median` | 0.41 |" in text
    assert "| `load_average` | [1.2, 1.1, 1] |" in text
    assert "| `samples` | (50 values) |" in text
    assert "| `latency_ms` | 0.03 |" in text and "| `ok` | true |" in text


def test_check_fails_until_the_page_is_rewritten(tmp_path: Path):
    d, out = tmp_path / "bench", tmp_path / "benchmarks.md"
    d.mkdir()
    (d / "x.json").write_text(json.dumps({"median_ms": 1.5}))
    assert page.main(_args(d, out, check=True)) == 1  # no page yet
    assert page.main(_args(d, out, check=False)) == 0
    assert page.main(_args(d, out, check=True)) == 0
    (d / "x.json").write_text(json.dumps({"median_ms": 1.6}))  # a new measurement
    assert page.main(_args(d, out, check=True)) == 1


def test_the_repository_page_is_up_to_date():
    repo = Path(__file__).resolve().parents[2]
    assert (
        page.main(_args(repo / "docs" / "bench", repo / "docs" / "benchmarks.md", check=True)) == 0
    )
