"""What the daemon processes (the controller, the firmware, the bridge's relay) keep out of
their imports: python-can's MDF4 support.

python-can imports asammdf, and with it pandas, at ``import can`` whenever asammdf is
installed, for its MF4 log format: 0.5 s or more of every such process's start on this
machine (``scripts/bench_startup.py``), and a campaign restarts the controller for nearly
every test. No daemon reads or writes MDF4 (``sbds-bench export`` does, in its own
process).
"""

from __future__ import annotations

import sys


def keep_asammdf_out() -> None:
    """Make ``import asammdf`` in this process fail as if asammdf were not installed (a
    ``None`` in ``sys.modules``), which python-can handles. Call it first, before anything
    imports ``can``; the process entry points do."""
    sys.modules.setdefault("asammdf", None)  # type: ignore[arg-type]
