"""Pieces every ``stise`` verb shares: the bad-input error, config loading, resolved-config output."""

from __future__ import annotations

import json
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
