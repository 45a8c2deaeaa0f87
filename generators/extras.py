"""Optional dependencies, imported where they are used, with a one-line message naming the extra.

The core install (``pip install stisebench``) generates, trains, evaluates and exports; a few
verbs need more, installed as extras:

===========  ==============  ==========================================================
extra        packages        needed by
===========  ==============  ==========================================================
``ray``      ``ray``         ``--executor ray`` (``stise generate``, ``stise sweep``)
``umap``     ``umap-learn``  the UMAP figures of ``stise robustness`` (or ``--no-umap``)
``view``     ``rerun-sdk``   ``stise view`` (Rerun recordings)
``lerobot``  ``lerobot``     reading a ``stise export lerobot`` folder with LeRobot
===========  ==============  ==========================================================

Examples
--------
>>> require("json", "none").__name__
'json'
>>> require("no_such_module_here", "ray", "for --executor ray")
Traceback (most recent call last):
...
generators.extras.MissingExtra: no_such_module_here is not installed; pip install stisebench[ray] (for --executor ray)
"""

from __future__ import annotations

import importlib
import sys
from types import ModuleType

__all__ = ["MissingExtra", "require"]


class MissingExtra(ImportError, ValueError):
    """An optional dependency is not installed; the one-line message names the extra to install.

    An :class:`ImportError` for code that tests imports, and a :class:`ValueError` so that the
    ``stise`` command reports it as bad input (one line, exit status 2).
    """


def require(module: str, extra: str, purpose: str | None = None) -> ModuleType:
    """Import `module`, or raise :class:`MissingExtra` saying ``pip install stisebench[<extra>]``.

    Parameters
    ----------
    module : str
        Module to import (``"ray"``, ``"umap"``, ``"rerun"``).
    extra : str
        The stisebench extra that installs it.
    purpose : str, optional
        What needs it, for the end of the message (``"for stise view"``).

    The import leaves torch's thread count as it was: importing umap would otherwise reset it to
    one thread a core (numba starts OpenMP, whose thread count torch shares), so that the runs a
    process trains after its first UMAP figure compute other floats than those before it.
    """
    torch = sys.modules.get("torch")
    threads = torch.get_num_threads() if torch is not None else None
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name != module and not module.startswith(f"{e.name}."):
            raise  # the module is there but one of its own imports is missing
        why = f" ({purpose})" if purpose else ""
        raise MissingExtra(f"{module} is not installed; pip install stisebench[{extra}]{why}") from None
    finally:  # importing umap (numba's OpenMP layer) sets the OpenMP threads that torch also uses
        if threads is not None and torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
