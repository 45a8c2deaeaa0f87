"""``stise cluster`` on a small synthetic dataset (and on the JIGSAWS sample when it is present).

The dataset is the ``tiny`` preset with three episodes per technique (nine trials, two throws
each, masks only, 16x16): DTW k-means on the tooltip paths must recover the three techniques.
The JIGSAWS run reads the sample through conftest's ``jigsaws_suturing`` fixture and skips when it
is absent.
"""

from __future__ import annotations

import json

import pytest

from stisebench.cli import main


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from generators.dataset import write_dataset
    from generators.spec import load_spec

    spec = load_spec(preset="tiny", overrides={"trials": {"per_combination": 3, "n_throws": 2},
                                               "image": {"width": 16, "height": 16, "modalities": ["mask"]}})
    return write_dataset(spec, tmp_path_factory.mktemp("cluster") / "data", progress=False)


def test_cluster_recovers_the_techniques_with_k_fixed(dataset, tmp_path, capsys):
    out = tmp_path / "k3"
    assert main(["cluster", "--data", str(dataset), "--k-min", "3", "--k-max", "3", "--out", str(out),
                  "--no-progress"]) == 0
    printed = capsys.readouterr().out
    result = json.loads((out / "clusters.json").read_text())
    assert result["chosen_k"] == 3 and "chosen k: 3" in printed
    assert result["ari"] >= 0.8 and f"ARI vs technique: {result['ari']:.3f}" in printed
    assert sorted(result["labels"]) == sorted(result["truth"]) and len(result["labels"]) == 9
    assert set(result["labels"].values()) == {0, 1, 2}
    assert result["n_trials"] == 9 and result["split"] == "train" and result["data"] == str(dataset)
    assert (out / "fig4.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    resolved = json.loads((out / "cluster.config.json").read_text())
    assert resolved["k_min"] == resolved["k_max"] == 3 and resolved["cluster"]["k_range"] == [3]


def test_cluster_chooses_k_over_a_range_and_writes_fig4(dataset, tmp_path, capsys):
    config = tmp_path / "cluster.json"
    config.write_text(json.dumps({"k_max": 5, "n_init": 2}))
    # the default --out is DATA/clusters; write elsewhere to keep the shared dataset clean
    out = tmp_path / "range"
    assert main(["cluster", "--data", str(dataset), "--config", str(config), "--k-max", "4", "--out", str(out),
                  "--no-progress"]) == 0
    result = json.loads((out / "clusters.json").read_text())
    per_k = {p["k"]: p for p in result["per_k"]}
    assert sorted(per_k) == [2, 3, 4]  # the flag beats the config file
    assert result["config"]["n_init"] == 2  # the config file beats the default
    assert result["chosen_k"] == max(per_k, key=lambda k: (per_k[k]["silhouette"], -k))
    assert all(-1 <= p["silhouette"] <= 1 and p["inertia"] > 0 for p in per_k.values())
    assert per_k[3]["ari"] >= 0.8
    assert (out / "fig4.png").stat().st_size > 1000
    assert f"chosen k: {result['chosen_k']}" in capsys.readouterr().out


def test_cluster_refuses_bad_input_in_one_line(dataset, tmp_path, capsys):
    assert main(["cluster", "--data", str(tmp_path / "nowhere")]) == 2
    assert main(["cluster", "--data", str(dataset), "--k-min", "9", "--out", str(tmp_path / "a")]) == 2
    assert main(["cluster", "--data", f"jigsaws:{tmp_path}", "--split", "train"]) == 2
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"k_maximum": 4}))
    assert main(["cluster", "--data", str(dataset), "--config", str(bad), "--out", str(tmp_path / "b")]) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("stise cluster: error:")]
    assert len(lines) == 4
    assert "not found" in lines[0] and "k <= 8" in lines[1] and "no stored splits" in lines[2]
    assert "k_maximum" in lines[3]
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_cluster_runs_on_jigsaws(tmp_path, capsys, jigsaws_suturing):
    out = tmp_path / "jigsaws"
    assert main(["cluster", "--data", f"jigsaws:{jigsaws_suturing}", "--k-max", "3", "--n-init", "1", "--out", str(out),
                  "--no-progress"]) == 0
    result = json.loads((out / "clusters.json").read_text())
    assert result["ari"] is None and result["chosen_k"] in (2, 3)  # JIGSAWS has no technique labels
    assert all(t["surgeon"] for t in result["truth"].values())
    assert "ARI vs technique: n/a" in capsys.readouterr().out
    assert (out / "fig4.png").is_file()
