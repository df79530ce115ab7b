"""The simulated rig, actuator ECU and physical plant (one process on the bench).

Subpackages: ``physics`` (suspension model, frequency and time domain, roads,
calibration) and ``actuator`` (the electromechanical absorber's circuit: the truth the
controller's duty mapping is tested against).
"""
