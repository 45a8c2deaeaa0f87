"""The file idioms every package here shares: strict dataclass construction, atomic writes, and bad data.

One copy of each, so a config class, the dataset writer, the trainer and the report all refuse
unknown keys with the same kind of message and never leave a half-written file behind.
:class:`DataError` is the one error for stored data that cannot be used (a corrupt chunk, a
missing array, a truncated checkpoint, ...); :func:`removed_on_error` takes back an output
folder that a command created when such an error stops it before it saved anything worth keeping.

Examples
--------
>>> import dataclasses, tempfile, pathlib
>>> @dataclasses.dataclass
... class Point:
...     x: int = 0
...     y: int = 0
>>> strict_from_dict(Point, {"x": 1}, "Point")
Point(x=1, y=0)
>>> strict_from_dict(Point, {"z": 1}, "Point")
Traceback (most recent call last):
...
ValueError: Point got unknown key(s) ['z']; remove them (known: x, y)
>>> path = pathlib.Path(tempfile.mkdtemp()) / "a.txt"
>>> atomic_write_text(path, "hello")
>>> path.read_text()
'hello'
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path


class DataError(ValueError):
    """Stored data that cannot be used: the message is one line naming the file and the fix.

    Raised where data is read (datasets, JIGSAWS and generic files, checkpoints, sweeps); the
    ``stise`` command line reports it as ``stise VERB: error: <message>`` with exit status 2.
    """


def strict_from_dict(cls, d: Mapping, where: str, error: type[Exception] = ValueError):
    """Build dataclass ``cls`` from mapping ``d``; unknown keys are an error, missing keys take defaults.

    Parameters
    ----------
    cls : dataclass type
    d : Mapping
        Field values, usually read from JSON.
    where : str
        What ``d`` is, for the message (``"TrainConfig"``, ``"spec.image"``).
    error : exception type
        Raised, with a one-line message, for a non-mapping ``d``, unknown keys, or a
        ``TypeError`` / ``ValueError`` from the constructor (its own validation).
    """
    if not isinstance(d, Mapping):
        raise error(f"{where} must be an object, got {type(d).__name__}")
    known = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(d) - set(known))
    if unknown:
        raise error(f"{where} got unknown key(s) {unknown}; remove them (known: {', '.join(known)})")
    try:
        return cls(**d)
    except (TypeError, ValueError) as e:
        if isinstance(e, error):
            raise
        raise error(f"{where}: {e}") from None


def atomic_write(path: str | Path, write: Callable[[Path], object]) -> None:
    """Call ``write(tmp)`` on a temporary sibling of ``path``, then rename it over ``path``.

    Readers see the old file or the new one, never a partial one; a failed ``write`` leaves no
    temporary file behind. ``write`` may also create a directory at ``tmp``, which then replaces
    an absent or empty directory at ``path``.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically; see :func:`atomic_write`."""
    atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


@contextlib.contextmanager
def removed_on_error(folder: str | Path, keep: Callable[[Path], bool] = lambda folder: False,
                     errors: tuple[type[BaseException], ...] = (DataError,)) -> Iterator[Path]:
    """Remove ``folder`` when the block raises one of ``errors``, if the block created it.

    A folder that existed with contents before the block is left alone (it holds earlier work),
    and so is one for which ``keep(folder)`` holds when the error arrives (e.g. it has a first
    checkpoint: the work is resumable); one that existed empty is emptied again. Any other
    exception leaves the folder as it is.

    Examples
    --------
    >>> import tempfile
    >>> out = Path(tempfile.mkdtemp()) / "run"
    >>> try:
    ...     with removed_on_error(out):
    ...         out.mkdir()
    ...         raise DataError("bad chunk")
    ... except DataError:
    ...     pass
    >>> out.exists()
    False
    """
    folder = Path(folder)
    existed = folder.exists()
    fresh = not existed or (folder.is_dir() and not any(folder.iterdir()))
    try:
        yield folder
    except errors:
        if fresh and folder.is_dir() and not keep(folder):
            if existed:  # the user's empty folder: emptied again, not removed
                for child in folder.iterdir():
                    shutil.rmtree(child) if child.is_dir() and not child.is_symlink() else child.unlink()
            else:
                shutil.rmtree(folder, ignore_errors=True)
        raise
