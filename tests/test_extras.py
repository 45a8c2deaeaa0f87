"""Optional dependencies: a missing extra is a one-line error that names it, and nothing is written."""

import sys

import pytest

from generators.extras import MissingExtra, require
from stisebench.cli import main


@pytest.fixture
def without(monkeypatch):
    """Make modules unimportable, as if their extra were not installed."""
    def hide(*names):
        for name in names:
            monkeypatch.setitem(sys.modules, name, None)
    return hide


def test_executor_ray_without_ray_names_the_extra(without, tmp_path, capsys):
    without("ray")
    out = tmp_path / "data"
    assert main(["generate", "--preset", "tiny", "--out", str(out), "--executor", "ray", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install stisebench[ray]" in err and "--executor ray" in err
    assert not out.exists()


def test_sweep_executor_ray_without_ray_writes_nothing(without, tmp_path, capsys):
    without("ray")
    out = tmp_path / "sweep"
    assert main(["sweep", "--preset", "tiny", "--factor", "light.intensity", "--severities", "1",
                 "--out", str(out), "--executor", "ray", "--no-progress"]) == 2
    assert "pip install stisebench[ray]" in capsys.readouterr().err
    assert not out.exists()


def test_view_without_rerun_names_the_extra(without, tmp_path, capsys):
    without("rerun")
    assert main(["view", str(tmp_path / "episode")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install stisebench[view]" in err


def test_umap_without_umap_names_the_extra(without):
    import numpy as np

    from eval.representation import _umap

    without("umap")
    with pytest.raises(MissingExtra, match=r"pip install stisebench\[umap\].*--no-umap"):
        _umap(np.zeros((5, 2), np.float32), {})


def test_require_is_an_import_error_and_a_value_error(without):
    without("ray")
    with pytest.raises(ImportError):
        require("ray", "ray")
    with pytest.raises(ValueError, match=r"^ray is not installed; pip install stisebench\[ray\]$"):
        require("ray", "ray")
    assert require("json", "none").dumps([1]) == "[1]"
