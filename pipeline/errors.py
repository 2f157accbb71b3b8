"""Exceptions the pipeline raises on purpose.

:class:`InputError` is bad input: the CLI turns it into exit code 2 and one line, the
service into a failed job with ``error.code`` = :attr:`InputError.code`.
:class:`Cancelled` is raised from a progress callback to stop a run between stages.
"""


class InputError(ValueError):
    """The input cannot be processed; the message names the problem in one line."""

    def __init__(self, message: str, code: str = "bad_input"):
        super().__init__(message)
        self.code = code


class Cancelled(RuntimeError):
    """Raised by a progress callback to stop a run cooperatively."""
