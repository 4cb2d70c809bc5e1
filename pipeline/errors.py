"""Errors a user can cause and fix, shared by the library, the CLI and the server.

Anything raised as a :class:`StalkbotError` is a problem with the input (a file, a parameter,
a request), not a bug: the CLI prints its message on one line and exits non-zero, the server
answers 4xx with it. Messages say what was wrong, where, and what to do.
"""


class StalkbotError(Exception):
    """A user-facing error: the message is complete and safe to show as is."""


class InputFileError(StalkbotError):
    """A file could not be read or is not what it claims to be; the message names the file."""

    def __init__(self, path: object, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self) -> tuple[type["InputFileError"], tuple[str, str]]:
        # Pickled with its two arguments (an exception pickles its message alone): a worker
        # process sends it back to the server, which would otherwise fail to rebuild it and
        # lose the worker pool.
        return type(self), (self.path, self.problem)


class Cancelled(StalkbotError):
    """A long operation was cancelled through its :class:`pipeline.progress.CancelToken`."""
