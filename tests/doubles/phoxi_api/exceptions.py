"""``phoxi_api.exceptions`` double: class names and hierarchy as in phoxi-api 1.1.0."""


class PhoXiError(Exception):
    """Base of everything the package raises."""


class PhoXiCommandError(PhoXiError):
    """A C API command failed."""


class PhoXiTimeoutError(PhoXiError):
    """A command or frame read did not finish in time."""


class PhoXiUninitializedError(PhoXiError):
    """The C API was not initialised."""


class PhoXiDisconnectedError(PhoXiError):
    """The device went away during the call."""


class PhoXiInvalidResponseError(PhoXiCommandError):
    """The C API answered something unreadable."""


class PhoXiErrorResponse(PhoXiCommandError):
    """The C API answered with an error status."""

    def __init__(self, status, message, error_code=None):
        super().__init__(f"Command failed, status: {status}, message: {message}, error code: {error_code}")


class PhoXiFrameError(PhoXiError):
    """A frame could not be obtained."""
