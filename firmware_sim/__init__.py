"""The simulated rig, actuator ECU and physical plant (one process on the bench).

Subpackages: ``physics`` (suspension model, frequency and time domain, roads,
calibration) and ``actuator`` (the electromechanical absorber's circuit: the truth the
controller's duty mapping is tested against).
"""

import os as _os

# The models are small dense matrices: BLAS threads only add contention with the other
# HIL processes (measured 3-7x slower on 2 cores); the user may still override it.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
