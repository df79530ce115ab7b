"""The test engineer's side: theory tools, campaigns, instrument drivers, recorder,
analysis and reports."""

import os as _os

# The models are small dense matrices: BLAS threads only add contention with the other
# HIL processes (measured 3-7x slower on 2 cores); the user may still override it.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
