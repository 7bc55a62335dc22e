"""``python -m skyseal`` is the ``skyseal`` command."""

from skyseal.cli import main

raise SystemExit(main())
