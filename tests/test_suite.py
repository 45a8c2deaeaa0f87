"""The benchmark suite (eval.suite, stise suite) on its tiny version: build, reference, score."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from eval.evaluate import run_name
from eval.suite import SUITES, SuiteError, build_suite, make_reference, read_suite, score_suite, suite_version
from generators.nuisance import FACTORS
from stisebench.cli import main
from stisenet.run import load_run

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "byom" / "knn.py"


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    folder = tmp_path_factory.mktemp("suite") / "tiny"
    build_suite("tiny", folder, progress=False)
    reference = make_reference(folder, progress=False)
    return folder, reference


def _tree(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


def test_the_suite_holds_every_factor_and_severity_plus_nominal_and_a_training_split(suite):
    folder, _ = suite
    m = read_suite(folder)
    tiny = SUITES["tiny"]
    assert m["version"] == suite_version(tiny) and m["complete"]
    levels = [lv["dataset"] for lv in json.loads((folder / "test" / "sweep.json").read_text())["levels"]]
    assert levels == ["nominal"] + [f"{f}=s{s}" for f in tiny.factors for s in tiny.severities]
    assert m["sizes"]["test_datasets"] == len(levels) and m["sizes"]["train_episodes"] > 0
    train = [json.loads(line) for line in (folder / "nominal" / "data" / "index.jsonl").open()]
    tests = {json.loads(line)["surgeon"] for line in (folder / "test" / "nominal" / "index.jsonl").open()}
    assert tests == {"surgeon_c"} == set(m["spec"]["splits"]["test"])
    assert {r["split"] for r in train if r["surgeon"] == "surgeon_c"} == {"test"}  # never trained on

def test_rebuilding_a_finished_suite_changes_nothing(suite, capsys):
    folder, _ = suite
    before = _tree(folder)
    assert main(["suite", "build", "--name", "tiny", "--out", str(folder), "--no-progress"]) == 0
    assert f"(tiny {suite_version(SUITES['tiny'])}): 5 test datasets" in capsys.readouterr().out
    after = _tree(folder)
    changed = [p for p in before if after.get(p) != before[p] and ("/episodes/" in p or p == "reference.json")]
    assert not changed and set(after) == set(before)  # no episode regenerated (indexes may be rewritten)


def test_another_suite_or_a_foreign_folder_is_refused(suite, tmp_path):
    folder, _ = suite
    manifest = json.loads((folder / "suite.json").read_text())
    other = tmp_path / "old"
    other.mkdir()
    (other / "suite.json").write_text(json.dumps(dict(manifest, version="0-0.0.1")))
    with pytest.raises(SuiteError, match="holds suite tiny version 0-0.0.1.*choose another --out"):
        build_suite("tiny", other, progress=False)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(SuiteError, match="not empty and holds no suite"):
        build_suite("tiny", foreign, progress=False)
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]


def test_a_shift_run_with_the_suites_settings_is_adopted_and_another_is_refused(suite, tmp_path, capsys):
    """`build --adopt` takes a folder holding the suite's data without its suite.json (what a
    `stise shift` run of the suite's settings leaves) and regenerates nothing; a folder whose
    training data is of another spec is refused with one line and left as it was."""
    import shutil

    folder, _ = suite
    run = tmp_path / "shift-run"
    shutil.copytree(folder, run)
    for name in ("suite.json", "reference.json"):
        (run / name).unlink()
    before = _tree(run)
    assert main(["suite", "build", "--name", "tiny", "--out", str(run), "--no-progress"]) == 2
    assert "--adopt it" in capsys.readouterr().err
    assert main(["suite", "build", "--name", "tiny", "--out", str(run), "--adopt", "--no-progress"]) == 0
    after = _tree(run)
    assert not [p for p in before if "/episodes/" in p and after[p] != before[p]]
    assert read_suite(run)["sizes"] == read_suite(folder)["sizes"]
    other = tmp_path / "other-run"
    shutil.copytree(folder, other)
    (other / "suite.json").unlink()
    header = json.loads((other / "nominal" / "data" / "dataset.json").read_text())
    header["spec"]["seed"] += 1
    (other / "nominal" / "data" / "dataset.json").write_text(json.dumps(header))
    before = _tree(other)
    assert main(["suite", "build", "--name", "tiny", "--out", str(other), "--adopt", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "cannot be adopted" in err and "nominal training data is of another spec" in err and "\n" not in err
    assert _tree(other) == before
    fewer = tmp_path / "fewer-levels"
    shutil.copytree(folder, fewer)
    (fewer / "suite.json").unlink()
    sweep = json.loads((fewer / "test" / "sweep.json").read_text())
    sweep["levels"] = sweep["levels"][:-1]  # a shift run at fewer severities
    (fewer / "test" / "sweep.json").write_text(json.dumps(sweep))
    before = _tree(fewer)
    assert main(["suite", "build", "--name", "tiny", "--out", str(fewer), "--adopt", "--no-progress"]) == 2
    assert "other factors or severities" in capsys.readouterr().err
    assert _tree(fewer) == before


def test_the_reference_is_each_factors_probe(suite):
    folder, reference = suite
    assert reference["probes"] == {"image.noise": "na:vis", "kinematics.noise": "na:kin"}
    assert set(reference["errors"]["image.noise"]) == {"0", "1", "5"}
    assert json.loads((folder / "reference.json").read_text()) == reference


def test_a_reference_probe_scores_ce_one_on_the_factors_it_is_the_reference_of(suite):
    """One seed: the stored errors are the probe's own, so its CE on its factors is 1 exactly."""
    folder, reference = suite
    runs = {m: load_run(folder / "nominal" / "seed-0" / "runs" / "split-test" / run_name(m, "causal"))
            for m in ("na:vis", "na:kin")}
    board = score_suite(folder, runs, progress=False)
    for factor, probe in reference["probes"].items():
        assert board["per_factor"][probe][factor]["ce"] == pytest.approx(1.0)
        errors = {s: 100 - a for s, a in board["per_factor"][probe][factor]["accuracy"].items()}
        assert errors == pytest.approx(reference["errors"][factor])
    assert [r["model"] for r in board["rows"]] and all(r["mce"] is not None for r in board["rows"])


def test_stise_suite_scores_an_outside_model_into_a_leaderboard(suite, tmp_path, capsys, monkeypatch):
    folder, _ = suite
    monkeypatch.setenv("BYOM_TRAIN", str(folder / "nominal" / "data"))
    out = tmp_path / "board"
    assert main(["suite", "score", "--suite", str(folder), "--model", f"{EXAMPLE}:make", "--out", str(out),
                 "--no-progress"]) == 0
    board = json.loads((out / "leaderboard.json").read_text())
    assert [r["model"] for r in board["rows"]] == ["knn"] and board["version"] == read_suite(folder)["version"]
    row = board["rows"][0]
    ces = [board["per_factor"]["knn"][f]["ce"] for f in SUITES["tiny"].factors]
    assert row["mce"] == pytest.approx(np.mean(ces))
    assert "| knn |" in (out / "leaderboard.md").read_text() and "leaderboard:" in capsys.readouterr().out


def test_scoring_needs_a_finished_suite_and_its_reference(suite, tmp_path, capsys):
    folder, _ = suite
    bare = tmp_path / "bare"
    bare.mkdir()
    for name in os.listdir(folder):
        if name != "reference.json":
            (bare / name).symlink_to(folder / name)
    out = tmp_path / "never"
    assert main(["suite", "score", "--suite", str(bare), "--model", f"{EXAMPLE}:make", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "has no reference.json: make it with `stise suite reference" in err and len(err.splitlines()) == 1
    assert not out.exists()
    assert main(["suite", "score", "--suite", str(tmp_path), "--model", f"{EXAMPLE}:make", "--out", str(out)]) == 2
    assert "is not a benchmark suite" in capsys.readouterr().err and not out.exists()


def test_the_version_changes_with_the_generator(monkeypatch):
    import generators.format as fmt
    from eval.suite import REVISION

    before = suite_version(SUITES["stisebench-c"])
    monkeypatch.setattr(fmt, "GENERATOR_VERSION", "9.9.9")
    assert suite_version(SUITES["stisebench-c"]) == f"{REVISION}-9.9.9" != before


def test_a_build_takes_the_reference_this_project_ships_for_its_version(suite, tmp_path, monkeypatch):
    import eval.suite as es

    folder, reference = suite
    shipped = tmp_path / "suites"
    shipped.mkdir()
    (shipped / f"tiny-{suite_version(SUITES['tiny'])}.reference.json").write_text(json.dumps(reference))
    monkeypatch.setattr(es, "SHIPPED", shipped)
    kept = (folder / "reference.json").read_text()
    (folder / "reference.json").unlink()
    try:
        build_suite("tiny", folder, progress=False)
        assert json.loads((folder / "reference.json").read_text()) == reference
    finally:
        (folder / "reference.json").write_text(kept)


def test_the_shipped_references_match_their_suites():
    from eval.suite import SHIPPED

    for path in SHIPPED.glob("*.reference.json"):
        ref = json.loads(path.read_text())
        assert path.name == f"{ref['suite']}-{ref['version']}.reference.json"
        factors = SUITES[ref["suite"]].factors or list(FACTORS)
        assert set(ref["errors"]) == set(factors)
        assert all(set(e) == {"0", *map(str, SUITES[ref["suite"]].severities)} for e in ref["errors"].values())
