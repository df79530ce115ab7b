"""``python -m bench.monitor``: the same as ``sbds-monitor``."""

import sys

from bench.monitor.cli import main

sys.exit(main())
