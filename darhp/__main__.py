"""``python -m darhp``: the ``darhp`` command."""

from .cli import main

raise SystemExit(main())
