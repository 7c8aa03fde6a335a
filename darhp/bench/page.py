"""``darhp bench page``: write the benchmarks page from the saved bench JSON.

Every measured number the documentation quotes comes from a ``darhp bench ... --json`` run
saved under ``docs/bench/<name>.json`` (an evaluation's JSON may sit there too). This
command turns those files into ``docs/benchmarks.md``: one section per file, in name order,
with the command that made it (its ``"command"`` key, when present), its headline table
(its ``"table"`` key: ``{"columns": [...], "rows": [[...], ...]}``, when present) and every
other scalar it holds, by dotted key. ``--check`` fails when the page is not what the files
give (CI runs it), so the page can never drift from the measurements.

Adding a benchmark: print JSON, save a run to ``docs/bench/<name>.json``, run
``darhp bench page``. A ``"table"`` key makes its section readable at a glance.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

DEFAULT_DIR = Path("docs/bench")
DEFAULT_PAGE = Path("docs/benchmarks.md")
MAX_LIST = 8  # longer lists are summarised by their length
SKIP_KEYS = {"table", "command", "title"}

HEADER = """# Benchmarks

Written by `darhp bench page` from the JSON files in `docs/bench/` (do not edit by hand:
`darhp bench page --check` fails in CI when this page and the files disagree). Each section
is one saved run: rerun its command to reproduce it on your machine. Machine: the numbers
were taken on the 2-core development box unless a section says otherwise; its `load_average`
(when recorded) says how busy it was.
"""


def _fmt(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return json.dumps(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return f"{v:.4g}" if abs(v) < 1e5 else f"{v:.3e}"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v).replace("|", "\\|").replace("\n", " ")


def _scalars(obj: Any, prefix: str = "") -> Iterator[tuple[str, str]]:
    """(dotted key, formatted value) of every scalar (or short list of scalars) in ``obj``."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not prefix and k in SKIP_KEYS:
                continue
            yield from _scalars(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(obj, list):
        if len(obj) <= MAX_LIST and all(not isinstance(x, dict | list) for x in obj):
            yield prefix, _fmt(obj)
        elif all(isinstance(x, dict) for x in obj) and len(obj) <= MAX_LIST:
            for i, x in enumerate(obj):
                yield from _scalars(x, f"{prefix}[{i}]")
        else:
            yield prefix, f"({len(obj)} values)"
    else:
        yield prefix, _fmt(obj)


def _table(t: Any) -> list[str]:
    cols, rows = t.get("columns"), t.get("rows")
    if not isinstance(cols, list) or not isinstance(rows, list):
        return []
    out = ["| " + " | ".join(_fmt(c) for c in cols) + " |", "|" + "---|" * len(cols)]
    out += ["| " + " | ".join(_fmt(c) for c in row) + " |" for row in rows if isinstance(row, list)]
    return [*out, ""]


def render(files: list[Path]) -> str:
    """The page for these JSON files (in the given order)."""
    parts = [HEADER]
    for f in files:
        data = json.loads(f.read_text())
        title = data.get("title", f.stem) if isinstance(data, dict) else f.stem
        parts.append(f"## {title}\n")
        # the page names the file as the repository does, wherever --dir points
        parts.append(f"File: `{(DEFAULT_DIR / f.name).as_posix()}`.")
        if isinstance(data, dict) and data.get("command"):
            parts.append(f" Command: `{data['command']}`.")
        parts.append("\n\n")
        if isinstance(data, dict) and isinstance(data.get("table"), dict):
            parts.append("\n".join(_table(data["table"])) + "\n")
        rows = list(_scalars(data))
        if rows:
            parts.append("<details><summary>all values</summary>\n\n| key | value |\n|---|---|\n")
            parts.append("".join(f"| `{k}` | {v} |\n" for k, v in rows))
            parts.append("\n</details>\n\n")
    return "".join(parts).rstrip() + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dir", type=Path, default=DEFAULT_DIR, help="folder of bench JSON files")
    parser.add_argument("--out", type=Path, default=DEFAULT_PAGE, help="the page to write")
    parser.add_argument("--check", action="store_true", help="fail if the page is out of date")


def main(args: argparse.Namespace) -> int:
    files = sorted(Path(args.dir).glob("*.json"))
    page = render(files)
    out = Path(args.out)
    if args.check:
        if not out.exists() or out.read_text() != page:
            print(
                f"{out} is out of date with {args.dir}/*.json: run `darhp bench page`",
                file=sys.stderr,
            )
            return 1
        return 0
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(page)
    print(f"wrote {out} from {len(files)} file(s)")
    return 0
