"""The package's own exceptions; each subclasses the built-in a caller would expect."""


class ConfigError(ValueError):
    """Bad user input: a controller file, an override, a rate, a model file.

    The message is one line and names the offending key or file; the CLI prints it and
    exits with status 2.
    """


class SolverError(RuntimeError):
    """The MPC solver failed or reported the problem infeasible.

    A run never lets this escape: the controller falls back and counts it.
    """


class ControllerError(TypeError):
    """A user's controller object breaks the loop's contract (``mpcism_mj.Controller``): not
    a ``Controller``, no ``m``, a command of the wrong shape or type.

    The message is one line and names the controller's class and what it got wrong.
    """
