"""One root error for everything a user can get wrong.

Every message names the file, key or value at fault and says what is expected, so the
CLI can print it as a single line and exit non-zero without a traceback.
"""

from __future__ import annotations


class MbctlError(Exception):
    """Root of all errors that mbctl reports to the user."""


class RobotError(MbctlError):
    """A URDF or its actuation sidecar is missing, malformed or inconsistent."""


class ConfigError(MbctlError):
    """A study file or an option has a missing, unknown or out-of-range value."""


class RegistryError(MbctlError):
    """A name (controller, reference model, trajectory) is unknown or registered twice."""


class SimulationError(MbctlError):
    """The closed loop diverged or produced non-finite values.

    joint: the joint that left its bounds, when known; t: the time [s] it did.
    """

    def __init__(self, message: str, *, joint: str | None = None, t: float | None = None):
        super().__init__(message)
        self.joint = joint
        self.t = t
        self.step: int | None = None  # the control step it happened in (the closed loop sets it)
