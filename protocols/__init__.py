"""Wire contracts shared by every process: the CAN DBC and codec, E2E protection,
bus factory, rig and DAQ wire formats, crash-safe records, and the common error root
and config loader that the command-line tools share."""

import os as _os

# The models are small dense matrices: BLAS threads only add contention with the other
# HIL processes (measured 3-7x slower on 2 cores); the user may still override it.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
