from vecsurf.cli import main

raise SystemExit(main())
