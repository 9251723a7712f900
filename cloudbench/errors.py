"""One family of user-facing errors: the CLI prints their message on one line and exits non-zero."""


class CloudbenchError(Exception):
    """An error caused by the input (scene, parameter, file, environment), not by a bug."""


class SceneError(CloudbenchError, ValueError):
    """A scene file, override or volume file is malformed; the message names the key or file and the value."""


class ParameterError(CloudbenchError, ValueError):
    """An unknown method, unknown parameter or a parameter value outside its declared range."""


class EnvironmentError_(CloudbenchError):
    """The machine lacks something a method needs (a GL context, a Mitsuba variant)."""


class Refused(CloudbenchError):
    """A method declined a scene before set-up, for a reason it declares (`Method.refusals`). The runner
    records it as a "refused" row; everywhere else it is an error like any other."""

    def __init__(self, method: str, reason: str, message: str):
        super().__init__(f"method {method} refuses: {message}")
        self.method, self.reason, self.message = method, reason, message

    def __reduce__(self):  # it travels between processes (a Dask worker's result)
        return Refused, (self.method, self.reason, self.message)
