"""The shared file idioms: strict dataclass construction and atomic writes."""

import dataclasses
import doctest

import pytest

from generators import fileio


def test_doctests():
    assert doctest.testmod(fileio, raise_on_error=False).failed == 0


def test_strict_from_dict_names_the_problem():
    @dataclasses.dataclass
    class C:
        n: int = 1

        def __post_init__(self):
            if self.n < 0:
                raise ValueError("n must be >= 0")

    class MyError(ValueError):
        pass

    with pytest.raises(MyError, match=r"spec\.c must be an object"):
        fileio.strict_from_dict(C, [1], "spec.c", MyError)
    with pytest.raises(MyError, match=r"spec\.c: n must be >= 0"):
        fileio.strict_from_dict(C, {"n": -1}, "spec.c", MyError)


def test_atomic_write_leaves_old_file_on_failure(tmp_path):
    path = tmp_path / "x.json"
    fileio.atomic_write_text(path, "old")

    def fail(tmp):
        tmp.write_text("half")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        fileio.atomic_write(path, fail)
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]
