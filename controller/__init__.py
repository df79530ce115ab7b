"""The controller: what would run on the vehicle ECU.

Modules by concern: ``config`` (ControllerConfig and its loader), ``scheduler`` (the
fixed-rate loop on absolute deadlines, period statistics, real-time setup),
``estimator`` (velocities from acceleration and travel), ``laws`` (control laws),
``damping`` (the actuator model: duty <-> damping), ``modes`` (mode manager), ``core``
(the one control step with the fail-safe rules). The controller knows only its config
and the bus: it never imports ``firmware_sim``.
"""
