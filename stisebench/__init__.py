"""StiseBench: the command-line front end (``stise``) over sim, generators, stisenet and eval."""

__version__ = "0.1.0"
