"""Error type shared by every stage.

Every problem caused by the user's input (a file, an option value) raises
:class:`PlenoptrackError`. The command-line interface turns it into a one-line
``error: ...`` message and exit code 2; library users can catch it.
"""

from __future__ import annotations

from os import PathLike


class PlenoptrackError(Exception):
    """Bad input: an unreadable or inconsistent file, an impossible option value.

    Parameters
    ----------
    message : str
        What is wrong, in one line.
    path : str or PathLike, optional
        The file the problem is in; it is prefixed to the message.
    """

    def __init__(self, message: str, path: str | PathLike | None = None):
        self.path = None if path is None else str(path)
        self.reason = message
        super().__init__(f"{self.path}: {message}" if self.path else message)


class ParameterError(PlenoptrackError):
    """A parameter value that is impossible, or that the data cannot satisfy.

    The message names the parameter as the library spells it (``eccentricity must
    satisfy 0 <= MIN < MAX <= 1, got (0.5, 0.2)``); the command line prints it with its
    option instead (``--eccentricity must satisfy ...``).

    Parameters
    ----------
    parameter : str
        The parameter's name: a field of the stage's parameters (e.g. ``LocateParams``)
        or a keyword argument.
    detail : str
        What is wrong, worded to follow the name: ``"must be positive, got -1.0"``.
    path : str or PathLike, optional
        The file the problem is in; it is prefixed to the message.
    """

    def __init__(self, parameter: str, detail: str, path: str | PathLike | None = None):
        self.parameter = parameter
        self.detail = detail
        super().__init__(f"{parameter} {detail}", path)
