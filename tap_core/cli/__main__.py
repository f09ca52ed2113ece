"""`python -m tap_core.cli ...` (as torchrun runs it) is `tap ...`."""

from tap_core.cli import main

raise SystemExit(main())
