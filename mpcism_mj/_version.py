"""The package's version, at the bottom of the layers: ``mpcism_mj.__version__`` re-exports it,
and nothing below the package's ``__init__`` needs to import the top to read it."""

__version__ = "0.2.0"  # as pyproject.toml's [project] version
