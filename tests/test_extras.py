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


def test_importing_umap_leaves_torchs_thread_count():
    """Importing umap starts numba's OpenMP layer, which resets the OpenMP threads torch shares; through
    ``require`` the count stays what the process set (the runs after a UMAP figure compute the same floats)."""
    pytest.importorskip("umap")
    import os
    import subprocess

    def threads_after(importing: str) -> int:
        code = f"import torch; torch.set_num_threads(1); torch.get_num_threads(); {importing}; print(torch.get_num_threads())"
        env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
        return int(out.stdout.split()[-1])

    assert threads_after("from generators.extras import require; require('umap', 'umap')") == 1
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    if usable > 1:  # what it guards against: a bare import takes a thread per usable core
        assert threads_after("import umap") > 1
