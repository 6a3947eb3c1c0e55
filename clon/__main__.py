from clon.cli import main

raise SystemExit(main())
