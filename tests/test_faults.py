"""Fault injection: bad stored data gives a one-line error naming the file, exit 2, and no output.

Each case breaks a copy of conftest's ``small_dataset`` (or of a run, an evaluation, a sweep, a
JIGSAWS or generic folder made here), drives the ``stise`` command line in-process
(:func:`stisebench.cli.main`), and checks the exit status, that stderr is one
``stise VERB: error:`` line naming the broken file, and that the verb's ``--out`` was not created
(or, for a folder that already held work, is byte for byte as it was). One test kills
``stise evaluate`` with SIGKILL half way and checks that a rerun gives the uninterrupted results
(the kill tests of ``stise generate``, ``stise sweep`` and ``stise train`` are beside their verbs'
other tests).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import REPO
from stisebench.cli import main

torch.set_num_threads(1)

MODEL = {"t_obs": 10, "vis_width": 4, "vis_depth": 2, "n_vis": 8, "n_kin": 16, "n_evt": 4, "e1_dim": 16,
         "e2_dim": 16, "m_hidden": 16, "d_hidden": 16, "lr": 0.005, "p2_steps": 1}
CONFIG = {"batch_size": 8, "stride": 2, "model": MODEL}
EVALUATE = ("--protocol", "held_out_technique", "--models", "lstm", "--settings", "causal", "--max-steps", "30",
            "--modalities", "kin,evt", "--no-progress")


@pytest.fixture(scope="module")
def config_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("config") / "train.json"
    path.write_text(json.dumps(CONFIG))
    return path


def stise(capsys, *argv) -> tuple[int, str]:
    """Run ``stise ARGV`` in-process: (exit status, stderr)."""
    capsys.readouterr()
    code = main([str(a) for a in argv])
    return code, capsys.readouterr().err


def assert_one_line(code: int, err: str, verb: str, *names) -> None:
    text = err.strip()
    assert code == 2, err
    assert text.startswith(f"stise {verb}: error: ") and "\n" not in text and "Traceback" not in text, err
    for name in names:
        assert str(name) in text, (name, text)


def folder_state(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def train_args(data, out: Path, config_file: Path, modalities: str = "kin,evt", steps: int = 1) -> list:
    return ["train", "--data", data, "--out", out, "--config", config_file, "--max-steps", steps,
            "--modalities", modalities, "--no-progress"]


# -- a dataset of ours ----------------------------------------------------------------------------

def first_train_episode(dataset: Path) -> Path:
    lines = [json.loads(line) for line in (dataset / "index.jsonl").read_text().splitlines()]
    return dataset / "episodes" / next(r["id"] for r in lines if r["split"] == "train")


def rewrite(array_dir: Path, change) -> None:
    """Replace a zarr array by ``change(its data)`` (same chunking along the frames)."""
    import zarr

    group = zarr.open_group(str(array_dir.parent), mode="r+")
    data = change(group[array_dir.name][:])
    group.create_array(array_dir.name, data=data, chunks=(16,) + data.shape[1:], overwrite=True)


def zero_bytes(path: Path) -> None:
    path.write_bytes(bytes(path.stat().st_size))


def cut_in_half(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def with_value(value: float):
    def change(kin: np.ndarray) -> np.ndarray:
        kin = kin.copy()
        kin[5, 3] = value
        return kin
    return change


def with_state(value: int):
    def change(state: np.ndarray) -> np.ndarray:
        state = state.copy()
        state[7] = value
        return state
    return change


#: (case, file or folder in the episode's data.zarr, how it is broken, words of the message, modalities)
DATASET_FAULTS = [
    ("zeroed kinematics chunk", "kinematics/c/1/0", zero_bytes, "is corrupt", "kin,evt"),
    ("truncated state chunk", "state/c/2", cut_in_half, "is corrupt", "kin,evt"),
    ("truncated events chunk", "events/c/0/0", cut_in_half, "is corrupt", "kin,evt"),
    ("truncated rgb chunk", "rgb/c/1/0/0/0", cut_in_half, "is corrupt", "vis,kin,evt"),
    ("zeroed mask chunk", "mask/c/3/0/0", zero_bytes, "is corrupt", "vis,kin,evt"),
    ("missing rgb chunk", "rgb/c/2/0/0/0", Path.unlink, "is missing", "vis,kin,evt"),
    ("missing array", "events", shutil.rmtree, "'events' is missing", "kin,evt"),
    ("missing image array", "mask", shutil.rmtree, "'mask' is missing", "kin,evt"),
    ("wrong dtype", "kinematics", lambda p: rewrite(p, lambda a: a.astype(np.float64)), "dtype float64", "kin,evt"),
    ("wrong shape", "kinematics", lambda p: rewrite(p, lambda a: a[:, :-1]), "shape", "kin,evt"),
    ("short image array", "rgb", lambda p: rewrite(p, lambda a: a[:-3]), "shape", "vis,kin,evt"),
    ("NaN in kinematics", "kinematics", lambda p: rewrite(p, with_value(np.nan)), "non-finite value nan", "kin,evt"),
    ("inf in kinematics", "kinematics", lambda p: rewrite(p, with_value(np.inf)), "non-finite value inf", "kin,evt"),
    ("state above the states", "state", lambda p: rewrite(p, with_state(11)), "outside -1..10", "kin,evt"),
    ("state below -1", "state", lambda p: rewrite(p, with_state(-2)), "outside -1..10", "kin,evt"),
]


@pytest.mark.parametrize("case, target, breaks, words, modalities", DATASET_FAULTS,
                         ids=[c[0] for c in DATASET_FAULTS])
def test_broken_episode_stops_train_before_it_writes(small_dataset, config_file, tmp_path, capsys,
                                                     case, target, breaks, words, modalities):
    data = tmp_path / "data"
    shutil.copytree(small_dataset, data)
    path = first_train_episode(data) / "data.zarr" / target
    assert path.exists(), path
    breaks(path)
    out = tmp_path / "run"
    code, err = stise(capsys, *train_args(data, out, config_file, modalities))
    named = path.parent if breaks is shutil.rmtree else path  # a missing array is named by its store
    assert_one_line(code, err, "train", named, words, "rerun stise generate")
    assert not out.exists()


def test_an_image_chunk_broken_after_opening_removes_the_new_run_folder(small_dataset, config_file, tmp_path,
                                                                        capsys):
    """Images are decoded when the trainer reads them, after the run folder is made: it is taken back."""
    data = tmp_path / "data"
    shutil.copytree(small_dataset, data)
    chunk = first_train_episode(data) / "data.zarr" / "rgb" / "c" / "0" / "0" / "0" / "0"
    cut_in_half(chunk)
    out = tmp_path / "run"
    out.mkdir()  # an empty folder of the user's stays, empty
    code, err = stise(capsys, *train_args(data, out, config_file, "vis,kin,evt"))
    assert_one_line(code, err, "train", chunk, "is corrupt")
    assert out.is_dir() and not any(out.iterdir())


# -- JIGSAWS and generic files --------------------------------------------------------------------

def fake_jigsaws(root: Path, transcription: str) -> tuple[Path, Path]:
    """A JIGSAWS task folder of two 90-frame trials; the second's transcription is ``transcription``."""
    task = root / "Suturing"
    (task / "kinematics" / "AllGestures").mkdir(parents=True)
    (task / "transcriptions").mkdir()
    rng = np.random.default_rng(0)
    for name, text in (("Suturing_B001", "1 45 G1\n46 90 G2\n"), ("Suturing_C001", transcription)):
        np.savetxt(task / "kinematics" / "AllGestures" / f"{name}.txt", rng.normal(size=(90, 76)), fmt="%.4f")
        (task / "transcriptions" / f"{name}.txt").write_text(text)
    return task, task / "transcriptions" / "Suturing_C001.txt"


@pytest.mark.parametrize("transcription, words", [
    ("", "empty transcription file"),
    ("\n\n", "empty transcription file"),
    ("1 45 G1\n46 95 G2\n", "outside the kinematics' frames 1-90"),
    ("0 45 G1\n", "outside the kinematics' frames 1-90"),
])
def test_bad_jigsaws_transcription(config_file, tmp_path, capsys, transcription, words):
    task, broken = fake_jigsaws(tmp_path, transcription)
    out = tmp_path / "run"
    code, err = stise(capsys, *train_args(f"jigsaws:{task}", out, config_file, "kin"))
    assert_one_line(code, err, "train", broken, words, "; ")
    assert not out.exists()


@pytest.fixture(scope="module")
def generic(small_dataset, tmp_path_factory) -> Path:
    from stisenet.data import open_dataset
    from stisenet.generic import write_generic

    return write_generic(list(open_dataset(small_dataset)), tmp_path_factory.mktemp("generic") / "g")


def nan_in_row_2(path: Path) -> None:
    lines = path.read_text().splitlines()
    lines[2] = "nan," + lines[2].split(",", 1)[1]
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("file, breaks, words", [
    ("states.csv", lambda p: p.write_text(""), "empty file"),
    ("states.csv", lambda p: p.write_text("start,end,state\n90,100,S1\n"), "outside the trial's 0..99"),
    ("kinematics.csv", nan_in_row_2, "non-finite value 'nan'"),
])
def test_bad_generic_files(generic, tmp_path, capsys, file, breaks, words):
    root = tmp_path / "generic"
    shutil.copytree(generic, root)
    path = sorted((root / "trials").iterdir())[0] / file
    breaks(path)
    out = tmp_path / "evaluation"
    code, err = stise(capsys, "evaluate", "--data", f"generic:{root}", "--out", out, *EVALUATE)
    assert_one_line(code, err, "evaluate", path, words, "; ")
    assert not out.exists()


# -- runs, evaluations and sweeps -----------------------------------------------------------------

@pytest.fixture(scope="module")
def kin_run(small_dataset, config_file, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "kin"
    assert main([str(a) for a in train_args(small_dataset, out, config_file, steps=2)]) == 0
    return out


@pytest.fixture(scope="module")
def evaluation(small_dataset, config_file, tmp_path_factory) -> Path:
    """An uninterrupted ``stise evaluate`` (3 held-out-technique splits x lstm, causal)."""
    out = tmp_path_factory.mktemp("evaluations") / "whole"
    assert main(["evaluate", "--data", str(small_dataset), "--out", str(out), "--config", str(config_file),
                 *EVALUATE]) == 0
    return out


@pytest.fixture(scope="module")
def sweep(tmp_path_factory) -> Path:
    """A kinematics-only sweep (one episode, no rendering): nominal and kinematics.noise=0.5."""
    from generators.spec import load_spec
    from generators.sweep import run_sweep

    spec = load_spec(preset="tiny", overrides={"trials": {"techniques": ["left_to_right"]},
                                               "image": {"modalities": []}})
    return run_sweep(spec, tmp_path_factory.mktemp("sweeps") / "s", factor="kinematics.noise", levels=[0.5],
                     progress=False)


def truncated_copy(run: Path, where: Path) -> tuple[Path, Path]:
    copy = where / run.name
    shutil.copytree(run, copy)
    checkpoint = copy / "checkpoints" / "last.pt"
    cut_in_half(checkpoint)
    return copy, checkpoint


def test_truncated_checkpoint_when_train_resumes(small_dataset, config_file, kin_run, tmp_path, capsys):
    run, checkpoint = truncated_copy(kin_run, tmp_path)
    before = folder_state(run)
    code, err = stise(capsys, *train_args(small_dataset, run, config_file, steps=4))
    assert_one_line(code, err, "train", checkpoint, "truncated or corrupt", "delete it")
    assert folder_state(run) == before  # not even train.config.json is rewritten


def test_truncated_checkpoint_of_a_pretrained_run(small_dataset, config_file, kin_run, tmp_path, capsys):
    run, checkpoint = truncated_copy(kin_run, tmp_path)
    out = tmp_path / "finetuned"
    code, err = stise(capsys, "finetune", "--pretrained", run, "--data", small_dataset, "--out", out,
                      "--config", config_file, "--max-steps", 1, "--no-progress")
    assert_one_line(code, err, "finetune", checkpoint, "truncated or corrupt")
    assert not out.exists()


def test_truncated_checkpoint_of_a_scored_run(kin_run, sweep, tmp_path, capsys):
    run, checkpoint = truncated_copy(kin_run, tmp_path)
    out = tmp_path / "robustness"
    code, err = stise(capsys, "robustness", "--runs", run, "--sweep", sweep, "--out", out, "--no-progress")
    assert_one_line(code, err, "robustness", checkpoint, "truncated or corrupt")
    assert not out.exists()


def test_truncated_checkpoint_when_evaluate_resumes(small_dataset, config_file, evaluation, tmp_path, capsys):
    out = tmp_path / "evaluation"
    shutil.copytree(evaluation, out)
    run = sorted((out / "runs").glob("*/lstm-causal"))[1]
    (run / "scores.json").unlink()  # the run is then resumed from its checkpoint, and scored
    cut_in_half(run / "checkpoints" / "last.pt")
    before = folder_state(out)
    code, err = stise(capsys, "evaluate", "--data", small_dataset, "--out", out, "--config", config_file, *EVALUATE)
    assert_one_line(code, err, "evaluate", run / "checkpoints" / "last.pt", "truncated or corrupt")
    assert folder_state(out) == before


@pytest.mark.parametrize("breaks, words", [
    (lambda s: shutil.rmtree(s / "kinematics.noise=0.5"), "is missing"),
    (lambda s: (s / "kinematics.noise=0.5" / "index.jsonl").write_text(""), "lacks episode(s) ['ep00000']"),
])
def test_sweep_missing_a_level(kin_run, sweep, tmp_path, capsys, breaks, words):
    broken = tmp_path / "sweep"
    shutil.copytree(sweep, broken)
    breaks(broken)
    out = tmp_path / "robustness"
    code, err = stise(capsys, "robustness", "--runs", kin_run, "--sweep", broken, "--out", out, "--no-progress")
    assert_one_line(code, err, "robustness", broken / "kinematics.noise=0.5", words, "rerun the same `stise sweep`")
    assert not out.exists()


# -- kill -9 --------------------------------------------------------------------------------------

def test_sigkill_during_evaluate_then_rerun_equals_an_uninterrupted_run(small_dataset, config_file, evaluation,
                                                                         tmp_path):
    out = tmp_path / "killed"
    argv = ["evaluate", "--data", str(small_dataset), "--out", str(out), "--config", str(config_file), *EVALUATE]
    env = dict(os.environ, OMP_NUM_THREADS="1")  # one thread, as in this process: the same floats
    proc = subprocess.Popen([sys.executable, "-m", "stisebench.cli", *argv], env=env, cwd=REPO,
                            start_new_session=True, stdout=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not list(out.glob("runs/*/*/scores.json")):  # the first run is scored
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    scored = list(out.glob("runs/*/*/scores.json"))
    assert 1 <= len(scored) < 3 and not (out / "results.json").exists(), "the kill came too late"
    assert main(argv) == 0
    assert timeless(out / "results.json") == timeless(evaluation / "results.json")
    for run in sorted((evaluation / "runs").glob("*/*")):
        assert timeless(out / run.relative_to(evaluation) / "scores.json") == timeless(run / "scores.json"), run
        assert (out / run.relative_to(evaluation) / "log.jsonl").read_bytes() == (run / "log.jsonl").read_bytes(), run


def timeless(path: Path):
    """A JSON file's content without its ``wall_s`` entries (training time: the one thing a rerun changes)."""
    def strip(value):
        if isinstance(value, dict):
            return {k: strip(v) for k, v in value.items() if k != "wall_s"}
        return [strip(v) for v in value] if isinstance(value, list) else value

    return strip(json.loads(path.read_text()))


def test_what_a_kill_leaves_before_the_header_is_resumed(tmp_path):
    """A kill between making ``episodes/`` and renaming the header into place (a sweep moving on to its
    next level) leaves an empty ``episodes/`` and ``.dataset.json.tmp``: the rerun takes the folder."""
    from generators.dataset import prepare_output
    from generators.format import dataset_header
    from generators.spec import SpecError, load_spec

    header = dataset_header(load_spec(preset="tiny"))
    out = tmp_path / "level"
    (out / "episodes").mkdir(parents=True)
    (out / ".dataset.json.tmp").write_text('{"format_ver')
    prepare_output(out, header)
    assert json.loads((out / "dataset.json").read_text()) == json.loads(json.dumps(header))
    other = tmp_path / "other"
    (other / "episodes" / "ep00000").mkdir(parents=True)  # an episode without a header is someone else's
    with pytest.raises(SpecError, match="holds no dataset"):
        prepare_output(other, header)


def test_a_value_error_is_one_line_unless_stise_traceback_asks_for_the_traceback(monkeypatch, capsys, tmp_path):
    import stisebench.cli as cli

    def bug(args):
        raise ValueError("operands could not be broadcast together")

    monkeypatch.setattr(cli, "_generate", bug)
    argv = ["generate", "--preset", "tiny", "--out", str(tmp_path / "out")]
    monkeypatch.delenv("STISE_TRACEBACK", raising=False)
    assert cli.main(argv) == 2
    assert capsys.readouterr().err == "stise generate: error: operands could not be broadcast together\n"
    monkeypatch.setenv("STISE_TRACEBACK", "1")
    with pytest.raises(ValueError, match="broadcast"):
        cli.main(argv)
