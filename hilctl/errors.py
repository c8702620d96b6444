"""hilctl's error tree. The CLI prints an error's message on one line and exits with its exit_code."""


class HilctlError(Exception):
    """Base of hilctl's errors: a message for people, no traceback."""

    exit_code = 2


class ProfileError(HilctlError):
    """A profile or a command-line override is invalid (file, key and value named in the message)."""


class ModelError(HilctlError):
    """A robot model (URDF) is missing or invalid."""


class LogError(HilctlError):
    """A run log cannot be written or read."""


class RunLogFailed(LogError):
    """The log could not be written during a run: the run was stopped as on any fault."""

    exit_code = 1


class SafetyFault(HilctlError):
    """Supervision or shaping stopped the run; `reason` says why."""

    exit_code = 1

    @property
    def reason(self) -> str:
        return str(self)
