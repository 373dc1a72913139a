"""Error types shared by the kernel, drivers and tasks (the kernel imports nothing above it)."""


class DeviceError(Exception):
    """Base of all driver errors."""


class DeviceUnavailable(DeviceError):
    """Retryable: the device is not reachable now (connection refused, timeout, busy)."""


class DeviceFault(DeviceError):
    """Unrecoverable without operator action (wrong identity, protective stop, e-stop, fault)."""


class MotionRefused(DeviceError):
    """A motion command was refused before being sent (workspace, limits, robot state)."""


class PerceptionFailed(Exception):
    """Perception found no credible result: a task failure, not a cell fault."""
