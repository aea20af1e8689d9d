"""``python -m slam ...`` == ``sensor-slam ...`` (runs the checkout it is started from)."""
from slam.cli import main

raise SystemExit(main())
