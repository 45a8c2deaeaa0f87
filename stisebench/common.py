"""Pieces every ``stise`` verb shares: the bad-input error, config loading, resolved-config output,
and the guard that takes back an output folder when bad data stops a verb."""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from pathlib import Path


class CliError(Exception):
    """Bad input: reported as one line, exit status 2."""


def load_config(path: str | None) -> dict:
    if path is None:
        return {}
    from generators.format import read_json

    d = read_json(path, CliError, "config file")
    if not isinstance(d, dict):
        raise CliError(f"{path} must hold a JSON object")
    return d


def write_resolved(out_dir: Path, verb: str, config: dict) -> Path:
    """Write the verb's resolved config as ``<out_dir>/<verb>.config.json`` (atomically)."""
    from generators.fileio import atomic_write_text

    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{verb}.config.json"
    atomic_write_text(path, json.dumps(config, indent=1, sort_keys=True))
    return path


def parse_list(text: str | None, kind=float) -> list | None:
    """``"1,2,3"`` -> ``[1.0, 2.0, 3.0]`` (None stays None); a bad item is a :class:`CliError`."""
    if text is None:
        return None
    try:
        return [kind(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise CliError(f"could not read {text!r} as a comma-separated list of {kind.__name__}s") from None


def guard_output(keep: Callable[[Path], bool], check: Callable[[Path], None] | None = None):
    """Decorate a verb that writes into ``args.out`` so that bad data leaves no output behind.

    ``check(out)``, when given, runs first (e.g. reading the checkpoint a resumed run will load, so
    a broken one is reported before anything is written). A
    :class:`~generators.fileio.DataError` raised by the verb then removes ``out`` if the verb
    created it and ``keep(out)`` does not hold (work worth resuming, such as a first checkpoint);
    see :func:`generators.fileio.removed_on_error`.
    """
    from generators.fileio import removed_on_error

    def decorate(verb):
        @functools.wraps(verb)
        def run(args, *rest, **kwargs) -> int:
            out = Path(args.out)
            if check is not None:
                check(out)
            with removed_on_error(out, keep):
                return verb(args, *rest, **kwargs)

        return run

    return decorate


def run_has_checkpoint(run_dir: Path) -> bool:
    """Whether a training run folder holds its last checkpoint (so it resumes, and is kept)."""
    from stisenet.train import CHECKPOINT_DIR, LAST_CHECKPOINT

    return (run_dir / CHECKPOINT_DIR / LAST_CHECKPOINT).is_file()


def check_run_checkpoint(run_dir: Path) -> None:
    """Read the last checkpoint of a run folder, where there is one: a broken file is a DataError naming it."""
    from stisenet.train import CHECKPOINT_DIR, LAST_CHECKPOINT, load_checkpoint

    if (run_dir / CHECKPOINT_DIR / LAST_CHECKPOINT).is_file():
        load_checkpoint(run_dir / CHECKPOINT_DIR / LAST_CHECKPOINT)
