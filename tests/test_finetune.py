"""stise finetune: weights carried over, read-out mapped through the state map, freezing, errors."""


import pytest
import torch

from generators.dataset import write_dataset
from generators.spec import load_spec
from stisebench.cli import main
from stisebench.verbs_finetune import head_map
from stisenet.train import load_checkpoint


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    root = tmp_path_factory.mktemp("ft")
    data = root / "sim"
    write_dataset(load_spec(preset="tiny", overrides={"image": {"modalities": []}}), data, progress=False)
    run = root / "pre"
    assert main(["train", "--data", str(data), "--variant", "na", "--modalities", "kin", "--max-steps", "30",
                 "--batch-size", "8", "--out", str(run), "--no-progress"]) == 0
    return data, run


def weights(run):
    return load_checkpoint(run / "checkpoints" / "last.pt")["model"]


def test_head_map_follows_the_native_to_jigsaws_map():
    native = ["S1 reaching", "S2 positioning", "S3 pushing", "S4 pulling tissue", "S9 transfer"]
    m = head_map(native, ["G1", "G3", "G6", "G7"])
    assert m == {"0": [0], "1": [2, 3], "2": [4], "3": []}


def test_same_vocabulary_keeps_the_head_and_freezing_holds(pretrained, tmp_path):
    data, pre = pretrained
    out = tmp_path / "ft"
    assert main(["finetune", "--pretrained", str(pre), "--data", str(data), "--freeze", "extractors.kin",
                 "--max-steps", "0", "--out", str(out), "--no-progress"]) == 0
    a, b = weights(pre), weights(out)
    assert all(torch.equal(a[k], b[k]) for k in a)  # step 0: exactly the pretrained weights
    assert main(["finetune", "--pretrained", str(pre), "--data", str(data), "--freeze", "extractors.kin",
                 "--max-steps", "10", "--out", str(out), "--no-progress"]) == 0
    c = weights(out)
    kin = [k for k in a if k.startswith("extractors.kin")]
    assert kin and all(torch.equal(a[k], c[k]) for k in kin)          # frozen
    assert any(not torch.equal(a[k], c[k]) for k in a if k.startswith("M."))  # the rest trains


def test_bad_finetune_calls(pretrained, tmp_path, capsys):
    data, pre = pretrained
    assert main(["finetune", "--pretrained", str(tmp_path), "--data", str(data), "--out", str(tmp_path / "x")]) == 2
    assert "not a training run" in capsys.readouterr().err
    assert main(["finetune", "--pretrained", str(pre), "--data", str(data), "--modalities", "vis",
                 "--out", str(tmp_path / "y")]) == 2
    assert main(["finetune", "--pretrained", str(pre), "--data", str(data), "--freeze", "nothing",
                 "--max-steps", "1", "--out", str(tmp_path / "z"), "--no-progress"]) == 2
    assert "freeze" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_sim_pretrained_to_jigsaws_maps_the_read_out(pretrained, tmp_path, jigsaws_suturing):
    _, pre = pretrained
    out = tmp_path / "jig"
    assert main(["finetune", "--pretrained", str(pre), "--data", f"jigsaws:{jigsaws_suturing}", "--users", "B",
                 "--max-steps", "0", "--out", str(out), "--no-progress"]) == 0
    a, b = weights(pre), weights(out)
    w_src, w = a["M.head.weight"], b["M.head.weight"]
    assert w.shape[0] == 15 and w_src.shape[0] == 11
    # G3 (id 2) <- S3 and S4 (ids 2, 3); G6 (id 5) <- S7 and S9 (ids 6, 8)
    assert torch.allclose(w[2], w_src[[2, 3]].mean(0)) and torch.allclose(w[5], w_src[[6, 8]].mean(0))
    assert all(torch.equal(a[k], b[k]) for k in a if not k.startswith("M.head"))
    assert main(["finetune", "--pretrained", str(pre), "--data", f"jigsaws:{jigsaws_suturing}", "--users", "B",
                 "--max-steps", "5", "--out", str(out), "--no-progress"]) == 0
