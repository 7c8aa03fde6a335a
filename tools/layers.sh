#!/usr/bin/env bash
# import-linter's contracts (pyproject.toml, [tool.importlinter]) over the installed layout
# (see view.sh).
set -euo pipefail
view="$("$(dirname "$0")/view.sh")"
cd "$view"
PYTHONPATH="$view" exec lint-imports "$view/../../pyproject.toml" "$@"
