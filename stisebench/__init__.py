"""StiseBench: the command-line front end (``stise``) over sim, generators, stisenet and eval."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("stisebench")  # the one literal is pyproject.toml's
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"
