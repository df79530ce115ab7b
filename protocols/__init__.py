"""The wire contracts: the CAN DBC, its value tables and codec, E2E protection and the
receive state machine, the rig (SCPI) and DAQ wire formats, crash-safe records, and the
project's exception root. It imports nothing of the project."""

import os as _os

# The models are small dense matrices: BLAS threads only add contention with the other
# HIL processes (3-7x slower on 2 cores); the user may still override it. Here because
# every process of the project imports this package first.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
