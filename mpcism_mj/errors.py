"""The package's own exceptions; each subclasses the built-in a caller would expect. And the
command line's parser, whose errors are one line with status 2 like every bad input."""

import argparse
import sys
import warnings
from pathlib import Path

_PACKAGE = str(Path(__file__).resolve().parent)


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


class DesignWarning(RuntimeWarning):
    """What the design cannot guarantee as it was asked: the ISM does not dominate the matched
    disturbance (the paper's own cart: U_max = 1 N against W + |(G B)^-1 G B_perp| w_u =
    1.02 N, the deficit counted in gamma), a declared noise or delay the design ignores. A
    RuntimeWarning, so that a filter on those sees it too."""


def warn(message: str, category: type[Warning] = DesignWarning) -> None:
    """``warnings.warn`` at the first frame outside this package: the line of the caller's
    script (or the command line's), not an internal one, so Python's default filter says it
    once per calling line."""
    level, frame = 2, sys._getframe(1)  # stacklevel 2: warn's caller
    while frame is not None and frame.f_code.co_filename.startswith(_PACKAGE):
        level, frame = level + 1, frame.f_back
    warnings.warn(message, category, stacklevel=level)


def how_many(size: int, per: str, noun: str = "entry", plural: str = "entries") -> str:
    """How many values a per-channel setting takes, for a message: ``1 entry`` when there
    is one channel (not "1 or 1 entries"), else ``1 or 3 entries (one per joint)``."""
    if size == 1:
        return f"1 {noun}"
    return f"1 or {size} {plural} (one per {per})"


class OneLineParser(argparse.ArgumentParser):
    """argparse with the package's bad-input contract: ``mpcism-mj: error: <message>``, one
    line on stderr, exit status 2 (no usage block)."""

    def error(self, message: str) -> None:
        self.exit(2, f"mpcism-mj: error: {message}\n")
