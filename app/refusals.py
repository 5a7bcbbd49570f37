"""What the station refuses, typed: each component (the loop, homing, hand-eye, the guided
calibration) raises one of these with its reason; the API maps each to its HTTP status
once (``app.api.main.ERROR_STATUS``)."""


class Refused(RuntimeError):
    """A request the station refuses, with the reason."""


class NotFound(Refused):
    """No such proposal, move or arm."""


class Conflict(Refused):
    """Not now: stale, already approved, busy, or no frame."""


class Locked(Refused):
    """The emergency stop is engaged."""
