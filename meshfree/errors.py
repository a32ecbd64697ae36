"""Exceptions raised for bad input and for detected numerical trouble.

Every message is one line that names the offending key (and the file when the scene came from one),
so the command line can print it verbatim and exit with status 2.
"""


class SceneError(ValueError):
    """A scene description is malformed or asks for something that cannot be built."""

    def __init__(self, message, *, key=None, source=None):
        self.message = message            # without the source and key prefix
        self.key = key
        self.source = source
        where = ""
        if source:
            where = f"{source}: "
        if key:
            where += f"[{key}] "
        super().__init__(f"{where}{message}")


class ExpressionError(SceneError):
    """An expression string is malformed or uses something outside the safe grammar."""


class SingularMomentError(SceneError):
    """The MLS moment matrix is singular or too ill-conditioned at an evaluation point."""

    def __init__(self, message, *, point=None, n_neighbours=None, key="discretization.efgm", source=None):
        self.point = point
        self.n_neighbours = n_neighbours
        super().__init__(message, key=key, source=source)


class NumericalError(RuntimeError):
    """A numerical failure detected during a solve (ill-conditioned system, NaN in a result)."""
