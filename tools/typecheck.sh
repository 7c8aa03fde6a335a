#!/usr/bin/env bash
# mypy over the installed layout: the folders planner/, comms/, service/, sim/ are the packages
# darhp.planner, ... (pyproject's package-dir), which mypy cannot see through setuptools'
# editable finder. So a view of symlinks, build/typecheck/darhp/, is made and checked.
# Usage: tools/typecheck.sh [mypy args...]   (default: every package)
set -euo pipefail
cd "$(dirname "$0")/.."
view=build/typecheck
rm -rf "$view"
mkdir -p "$view/darhp"
for f in darhp/*.py darhp/py.typed; do
    [ -e "$f" ] && ln -s "$PWD/$f" "$view/darhp/$(basename "$f")"
done
for pkg in planner comms service sim; do
    ln -s "$PWD/$pkg" "$view/darhp/$pkg"
done
if [ "$#" -eq 0 ]; then
    set -- -p darhp
fi
MYPYPATH="$view" exec mypy "$@"
