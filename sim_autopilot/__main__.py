"""``python -m sim_autopilot``."""

from .cli import main

raise SystemExit(main())
