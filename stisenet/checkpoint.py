"""Reading a run's torch files (checkpoints) with one error for a file that is cut short or overwritten.

A checkpoint is written atomically (:mod:`stisenet.train`), so a kill never leaves a half-written
one; a truncated file comes from a full disk, a copy cut short or an edit. :func:`read_torch_file`
turns whatever ``torch.load`` raises for it (``RuntimeError`` from the zip reader, ``EOFError``,
an unpickling error ...) into a one-line :class:`~generators.fileio.DataError` naming the file.
"""

from __future__ import annotations

from pathlib import Path

import torch

from generators.fileio import DataError

__all__ = ["CHECKPOINT_FIX", "read_torch_file"]

#: What to do about a broken checkpoint of a run.
CHECKPOINT_FIX = ("restore it, or delete it and rerun the command that trained the run "
                  "(stise train / stise evaluate start that run over)")


def read_torch_file(path: str | Path, what: str = "checkpoint", fix: str = CHECKPOINT_FIX):
    """``torch.load(path, map_location="cpu", weights_only=True)``, or a :class:`DataError`.

    Parameters
    ----------
    path : str or pathlib.Path
        The file.
    what : str
        What the file is, for the message.
    fix : str
        What the user should do, for the message.

    Raises
    ------
    DataError
        ``<path>: <what> not found; <fix>`` or ``<path>: <what> is truncated or corrupt (...); <fix>``.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: {what} not found; {fix}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises RuntimeError, EOFError, UnpicklingError, OSError ... for a broken file
        raise DataError(f"{path}: {what} is truncated or corrupt (torch.load: {type(e).__name__}); {fix}") from None
