#!/usr/bin/env bash
# Make build/view/darhp/: the installed layout as symlinks (darhp/planner -> planner/, ...).
# pyproject maps the folders planner/, comms/, service/, sim/ to darhp.planner, ... through
# setuptools' editable finder, which static tools (mypy, import-linter) cannot see; they
# read this view instead. Prints the view's root. Sourced by typecheck.sh and layers.sh.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
view="$repo/build/view"
rm -rf "$view"
mkdir -p "$view/darhp"
for f in "$repo"/darhp/*; do
    ln -s "$f" "$view/darhp/$(basename "$f")"
done
for pkg in planner comms service sim; do
    ln -s "$repo/$pkg" "$view/darhp/$pkg"
done
echo "$view"
