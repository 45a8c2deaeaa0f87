"""The two file idioms every package here shares: strict dataclass construction and atomic writes.

One copy of each, so a config class, the dataset writer, the trainer and the report all refuse
unknown keys with the same kind of message and never leave a half-written file behind.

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

import dataclasses
import os
import shutil
from collections.abc import Callable, Mapping
from pathlib import Path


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
