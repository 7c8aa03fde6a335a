#!/usr/bin/env bash
# mypy over the installed layout (see view.sh). Usage: tools/typecheck.sh [mypy args...]
# (default: every package).
set -euo pipefail
view="$("$(dirname "$0")/view.sh")"
if [ "$#" -eq 0 ]; then
    set -- -p darhp
fi
MYPYPATH="$view" exec mypy "$@"
