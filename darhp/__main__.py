from darhp.cli import main

raise SystemExit(main())
