"""Train and score a list of models under an evaluation protocol: the paper's Tables III/IV.

For every split of the protocol (``eval.protocols``), every model (the variants of
:mod:`stisenet.variants`: ``stisenet``, ``no``, ``na`` and the kinematics-only baselines) and
every setting (causal, non-causal), one model is trained on the split's training trials with
the same budget (``max_steps`` in ``budget_unit``, same batch size and seed) and scored on its
test trials. The budget counts P1 (predictor) updates by default: StiseNet and NO, whose
scheduled optimizer spends ``p2_steps`` of every ``p1_steps + p2_steps`` updates on the
adversaries, then make as many predictor updates as NA and the baselines
(:func:`stisenet.variants.updates_for_budget`); ``budget_unit="updates"`` counts every update.

Validation and early stopping. With ``val_fraction`` > 0 each split's validation trials are
carved from its training trials only (:func:`eval.protocols.hold_out_validation`: a seeded draw
of that share, at least one), every run validates on them (every ``base_config.val_every``, in
the budget unit, and at the end) and is scored with its best checkpoint (``checkpoints/best.pt``);
``base_config.patience`` > 0 stops a run early (:mod:`stisenet.train`). Outside models are built
from the same, reduced, training trials.

Metrics are computed per test trial (frame accuracy, segmental edit score, F1@{10,25,50};
``eval.metrics``), averaged over the trials of a split, then averaged over splits (mean and
standard deviation across splits). Beside them, ``accuracy_pooled`` is the frame accuracy over
the pooled frames (correct / labelled frames, :func:`eval.metrics.frame_counts`) of a split's test
trials in a per-split row, and of every split's test trials in a model's row: the "micro" frame
accuracy most JIGSAWS papers report, which weights long trials more. Outside models (``predictors``, :mod:`eval.predictor`) are
built per split from its training trials and scored the same way, through the same predictor
protocol as the trained runs.

Every causal run is scored in both inference modes (:mod:`stisenet.run`): in the ``causal`` table
as the paper reads trials (each frame from the ``t_obs``-frame window ending at it), and in the
``causal (stream)`` table streamed (one pass over each trial, the recurrent state carried from
its first frame). The non-causal rows train with ``inference="window"`` and without
``chunk_length`` (both are for causal models only).

Output folder::

    OUT/
      results.json           {"protocol", "split_source", "splits", "models", "max_steps", "budget_unit",
                              "val_fraction", "averaging", "runs": [RUN, ...],
                              "tables": [{"setting", "rows": [ROW, ...], "per_split": [SPLIT_ROW, ...]}]}
      results.md             the same tables in Markdown
      runs/<split>/<model>-<setting>/   each training run (resumable), its scores.json (window
                                        mode) and, causal, scores-stream.json

A table's ``setting`` is ``"non-causal"``, ``"causal"`` or ``"causal (stream)"``.
``ROW = {"model", "<metric>", "<metric>_std" for every metric of eval.metrics.METRICS, "accuracy_pooled"}``
(plus the runs' mean training record, below) and ``SPLIT_ROW = {"split", "model", "<metric>",
"accuracy_pooled", "n_trials", "n_frames"}`` (``n_frames``: labelled test frames), per split in
protocol order, then per model; percentages are rounded to two decimals. ``split_source`` is the
splits' :attr:`eval.protocols.Split.source` (a list where they differ).

``RUN`` (and a run's scores.json ``"training"``) records ``updates`` (total), ``p1_updates``,
``best_step`` (updates done at the best validation; null without validation), ``best_accuracy``,
``stopped_early``, ``wall_s`` (seconds in the training loop) and ``checkpoint`` (the one scored);
a table row holds their means over the splits (``best_step`` null unless every split has one).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from eval.metrics import METRICS, frame_counts, score_trials
from eval.predictor import RunPredictor, call_factory, predict_labels
from eval.protocols import Split, hold_out_validation, make_splits  # noqa: F401 (make_splits: part of the API)
from generators.fileio import atomic_write_text
from stisenet.variants import BASELINES, BUDGET_UNITS, VARIANTS

#: The rows of a table: every variant (:mod:`stisenet.variants`).
MODELS = VARIANTS
SETTINGS = {"non-causal": False, "causal": True}
#: The table of the causal runs scored in stream mode.
STREAM_TABLE = "causal (stream)"


def parse_model(name: str) -> tuple[str, tuple[str, ...] | None]:
    """A table row's model: a variant, optionally with its own inputs after a colon.

    ``"na"`` reads the base config's modalities; ``"na:vis"`` only the images, ``"na:kin+evt"``
    kinematics and events (modalities joined by ``+``). Raises a one-line ``ValueError`` for an
    unknown variant or modality.

    Examples
    --------
    >>> parse_model("na"), parse_model("na:vis"), parse_model("stisenet:kin+vis")
    (('na', None), ('na', ('vis',)), ('stisenet', ('vis', 'kin')))
    """
    from stisenet.config import MODALITIES

    variant, _, inputs = name.partition(":")
    if variant not in MODELS:
        raise ValueError(f"unknown model {name!r}: use a variant ({', '.join(MODELS)}), optionally with its inputs "
                         "after a colon (na:vis, na:kin+evt)")
    if not inputs:
        return variant, None
    own = inputs.split("+")
    if not set(own) <= set(MODALITIES) or len(set(own)) != len(own):
        raise ValueError(f"model {name!r}: inputs {inputs!r}; join distinct modalities of {', '.join(MODALITIES)} "
                         "with '+'")
    return variant, tuple(m for m in MODALITIES if m in own)


def run_name(model: str, setting: str) -> str:
    """A run's folder name under ``runs/<split>/``: ``"na-causal"``, ``"na-vis-causal"`` ..."""
    return f"{model.replace(':', '-').replace('+', '-')}-{setting}"


def model_config(base, model: str, causal: bool, has_events: bool):
    """The TrainConfig of one table row: the base config with the row's variant, setting and inputs.

    ``model`` is a variant, or a variant with its own inputs (:func:`parse_model`). The
    kinematics-only baselines drop the visual options (U-Net initialisation, frozen trunk), as does
    a row without images, and a row that does not read both images and kinematics drops
    ``kin_dropout``; the non-causal rows drop stream inference and ``chunk_length``, which
    need a causal model.
    """
    m = base.model
    variant, own = parse_model(model)
    if own is not None and "evt" in own and not has_events:
        raise ValueError(f"model {model!r} reads events, which the trials lack; drop '+evt'")
    modalities = (("kin",) if variant in BASELINES else own if own is not None
                  else tuple(x for x in m.modalities if x != "evt" or has_events))
    visual = {} if "vis" in modalities else {"unet_init": None, "freeze_vis_trunk": False}
    if not {"vis", "kin"} <= set(modalities):
        visual["kin_dropout"] = 0.0  # it makes a fused model read its images; a row of one input has none to blank
    causal_only = {} if causal else {"chunk_length": None}
    inference = m.inference if causal else "window"
    vis_only = {} if "vis" in modalities else {"mask_channel": "input"}
    model_cfg = replace(m, variant=variant, causal=causal, modalities=modalities, inference=inference, **vis_only)
    return replace(base, model=model_cfg, **visual, **causal_only)


#: What :func:`score_predictor` returns: every metric, the pooled accuracy and its counts.
SCORE_KEYS = (*METRICS, "accuracy_pooled", "n_correct", "n_frames", "n_trials")
AVERAGING = ("per test trial, then mean over trials, then mean (± std) over splits; accuracy_pooled: "
             "correct / labelled frames pooled over the test trials (of a split, or of every split)")


def score_predictor(predictor, test_trials, name: str = "model") -> dict:
    """Scores of a :class:`eval.predictor.Predictor` on test trials: :data:`SCORE_KEYS`.

    Every metric per trial, then the mean over trials; ``accuracy_pooled`` over the pooled frames,
    from ``n_correct`` of ``n_frames`` labelled frames; ``n_trials``.
    """
    preds = [predict_labels(predictor, t, len(t.state_names), name) for t in test_trials]
    gts = [t.state for t in test_trials]
    scores = score_trials(preds, gts)
    n_correct, n_frames = (int(n) for n in np.sum([frame_counts(p, g) for p, g in zip(preds, gts)], axis=0))
    scores.update(accuracy_pooled=100.0 * n_correct / n_frames, n_correct=n_correct, n_frames=n_frames,
                  n_trials=len(test_trials))
    return scores


TRAINING_FIELDS = ("updates", "p1_updates", "best_step", "wall_s")  # averaged into the table rows


def _score_run(run_dir: Path, test_trials, mode: str = "window") -> dict:
    """The scores of a trained run read in inference ``mode``, with its ``"training"`` record: its
    scores.json (window) or scores-stream.json when that has every key (older ones lack the counts or
    the record), else scored now."""
    from stisenet.run import load_run
    from stisenet.train import BEST_CHECKPOINT, CHECKPOINT_DIR, LAST_CHECKPOINT, run_summary

    cache = run_dir / ("scores.json" if mode == "window" else f"scores-{mode}.json")
    if cache.exists():
        scores = json.loads(cache.read_text())
        if all(k in scores for k in (*SCORE_KEYS, "training")):
            return scores
    training = run_summary(run_dir)
    training["checkpoint"] = BEST_CHECKPOINT if training["best_step"] is not None else LAST_CHECKPOINT
    run = load_run(run_dir, checkpoint=run_dir / CHECKPOINT_DIR / training["checkpoint"])
    scores = score_predictor(RunPredictor(run, mode=mode), test_trials, run_dir.name) | {"training": training}
    atomic_write_text(cache, json.dumps(scores, indent=1))
    return scores


def _outside_predictor(factory, train_trials, name: str):
    """The predictor of one split: ``factory`` called with the training trials, or a Predictor as it is."""
    if not isinstance(factory, type) and callable(getattr(factory, "predict", None)):
        return factory
    return call_factory(factory, f"model {name!r}", list(train_trials))


def _check_arguments(models, settings, predictors: dict, budget_unit: str, val_fraction: float, base_config) -> None:
    for m in models:
        parse_model(m)
    bad = [s for s in settings if s not in SETTINGS]
    if bad:
        raise ValueError(f"unknown setting(s) {bad}; use causal and/or non-causal")
    clash = sorted(set(predictors) & set(models))
    if clash or not (models or predictors):
        raise ValueError(f"outside models named like variants: {clash}; rename them" if clash
                         else "no model to evaluate")
    if budget_unit not in BUDGET_UNITS:
        raise ValueError(f"budget unit {budget_unit!r}; use one of {', '.join(BUDGET_UNITS)}")
    if not (isinstance(val_fraction, (int, float)) and 0 <= val_fraction < 1):
        raise ValueError(f"val_fraction {val_fraction!r}; use a number in [0, 1) (0: no validation)")
    if base_config.patience > 0 and val_fraction == 0:
        raise ValueError(f"patience {base_config.patience} (early stopping) needs validation trials; "
                         "give val_fraction > 0 or patience 0")


def evaluate(trials: Sequence, splits: list[Split], base_config, out: str | Path, *, models=MODELS,
             settings=tuple(SETTINGS), max_steps: int = 500, budget_unit: str = "p1", val_fraction: float = 0.0,
             device: str = "cpu", progress: bool = True, protocol: str = "",
             predictors: Mapping[str, Any] | None = None, cotrain: Mapping[str, Any] | None = None) -> dict:
    """Train every (split, model, setting), score outside predictors, and write the tables; rerunning resumes.

    Parameters
    ----------
    trials : sequence of Trial
        Every trial the splits refer to.
    splits : list of Split
    base_config : stisenet.train.TrainConfig
        Shared by every run; each row changes only the variant, the setting and (for the
        kinematics-only baselines) the modalities. Its ``val_every`` and ``patience`` apply
        when validating; its ``budget_unit`` is replaced by ``budget_unit``.
    models : sequence of str
        Variants of this project to train and score (may be empty when ``predictors`` are given).
    max_steps : int
        Every run's budget, in ``budget_unit``.
    budget_unit : {"p1", "updates"}
        ``"p1"`` (default): P1 (predictor) updates, equal across variants; ``"updates"``: all updates.
    val_fraction : float
        Share of each split's training trials to validate on (see the module notes); 0: none.
    predictors : mapping of str to callable or Predictor, optional
        Outside models, name -> a factory called once per split with that split's training trials
        (a list of Trial) that returns a :class:`eval.predictor.Predictor`, or a Predictor used as
        it is on every split (a model trained elsewhere). Each is scored on every split's test
        trials exactly as the trained runs are; its row goes to the ``causal`` table when it says
        ``causal = True``, else to ``non-causal`` (docs/predictors.md). Outside models are scored
        before the split's runs train, so a bad one stops the evaluation early; their scores are
        not cached.
    cotrain : mapping, optional
        Co-training inside every split: ``{"data": URI, "trials": [Trial, ...], "real_share": F}``,
        the trials already relabelled into the data's states
        (:func:`stisenet.plan.cotraining_trials`). Each run of this project's models trains on its
        split's training trials mixed with them, one side repeated so that about F of the trial
        seconds are the split's (:func:`stisenet.transfer.cotraining_mix`); validation and test
        trials stay the split's own, and outside models get the split's trials alone. results.json
        records ``cotrain``: the data, the share asked for and the range reached over the splits. A
        row reading an input the co-trained trials lack raises ``ValueError`` before any work.

    Returns
    -------
    dict
        What results.json holds: one table per setting asked for (and per setting of an outside
        model), and after ``causal`` the ``causal (stream)`` table of the same runs streamed.
    """
    predictors = dict(predictors or {})
    _check_arguments(models, settings, predictors, budget_unit, val_fraction, base_config)
    base_config = replace(base_config, budget_unit=budget_unit)
    by_id = {t.id: t for t in trials}
    mixed = [*trials, *(cotrain["trials"] if cotrain is not None else ())]  # what the runs' training trials hold
    has_events = all(t.events is not None and t.events.shape[1] > 0 for t in mixed)
    if cotrain is not None:  # before any work: every input a row reads, the co-trained trials must hold
        from stisenet.plan import check_modalities

        for model in models:
            row = model_config(base_config, model, True, has_events)  # the setting changes no input
            check_modalities(cotrain["trials"], row.model.modalities, "co-trained", row.model.in_channels == 4)
    out = Path(out)
    scores: dict[tuple[str, str], list[dict]] = {}
    runs = []
    carved = [hold_out_validation(split, val_fraction, base_config.seed) if val_fraction > 0 else (split, ())
              for split in splits]  # before any training: a split too small to validate on stops here
    reached = []  # the real share of every split's co-training mix
    for split, val_ids in carved:
        sets = [[by_id[i] for i in ids] for ids in (split.train_ids, val_ids, split.test_ids)]
        for name, factory in predictors.items():
            predictor = _outside_predictor(factory, sets[0], name)
            setting = "causal" if getattr(predictor, "causal", False) else "non-causal"
            scores.setdefault((setting, name), []).append(score_predictor(predictor, sets[2], name))
        if cotrain is not None:
            from stisenet.transfer import cotraining_mix

            mix, share = cotraining_mix(sets[0], list(cotrain["trials"]), cotrain["real_share"])
            sets[0] = mix
            reached.append(round(share, 4))
        for setting in settings:
            for model in models:
                run_dir = out / "runs" / split.name.replace("/", "-").replace("=", "-") / run_name(model, setting)
                cfg = model_config(base_config, model, SETTINGS[setting], has_events)
                label = f"split {split.name}: {model}, {setting}"
                for mode, result in _run(cfg, sets, run_dir, max_steps, device, progress, label).items():
                    table = STREAM_TABLE if mode == "stream" else setting
                    scores.setdefault((table, model), []).append(result)
                runs.append({"split": split.name, "model": model, "setting": setting,
                             "run": str(run_dir.relative_to(out)), **result.get("training", {})})
    names = list(models) + list(predictors)
    sources = list(dict.fromkeys(s.source for s in splits))
    result = {"protocol": protocol, "split_source": sources[0] if len(sources) == 1 else sources,
              "splits": [s.name for s in splits], "models": names, "max_steps": max_steps,
              "budget_unit": budget_unit, "val_fraction": val_fraction, "averaging": AVERAGING,
              "runs": runs, "tables": _tables(scores, names, settings, splits)}
    if cotrain is not None:  # only then: the results of evaluations without co-training stay as they were
        result["cotrain"] = {"data": str(cotrain["data"]), "real_share": cotrain["real_share"],
                             "trials": len(cotrain["trials"]), "reached": [min(reached), max(reached)]}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "results.json", json.dumps(result, indent=1))
    atomic_write_text(out / "results.md", to_markdown(result))
    return result


def _run(cfg, sets, run_dir: Path, max_steps: int, device, progress: bool, label: str) -> dict[str, dict]:
    """Train one run (unless its scores.json is there) on (train, validation, test) trial lists ``sets``
    and score it on the test trials: mode -> scores, ``"window"`` and, for a causal run, ``"stream"``."""
    from stisenet.runconfig import ResolvedRun, check_same_run
    from stisenet.train import CONFIG_FILE, train

    train_trials, val_trials, test_trials = sets
    if (run_dir / "scores.json").exists():  # finished before: only if it is this run (train checks the others)
        resolved = ResolvedRun.from_data(cfg, train_trials, val_trials, 1)
        check_same_run(run_dir / CONFIG_FILE, resolved.to_dict(), where=str(run_dir), depth=1, ignore=("world_size",),
                       fix="pass another --out, or delete that folder to train it again")
        _check_budget(run_dir, cfg, max_steps)
    else:
        if progress:  # which run the progress bar below belongs to
            print(f"{label} -> {run_dir}", flush=True)
        train(cfg, train_trials, val_trials, run_dir, max_steps=max_steps, device=device, progress=progress)
    modes = ("window", "stream") if cfg.model.causal else ("window",)
    return {mode: _score_run(run_dir, test_trials, mode) for mode in modes}


def _check_budget(run_dir: Path, cfg, max_steps: int) -> None:
    """Refuse to reuse a finished run trained for another budget than ``max_steps`` (an early-stopped
    run counts as finished): its scores would stand under a budget it never had."""
    from stisenet.train import run_summary
    from stisenet.variants import updates_for_budget

    done, wanted = run_summary(run_dir), updates_for_budget(max_steps, cfg.budget_unit, cfg.model)
    if done["updates"] != wanted and not done["stopped_early"]:
        raise ValueError(f"{run_dir} was trained for {done['updates']} updates and this evaluation asks for {wanted} "
                         f"(--max-steps {max_steps} {cfg.budget_unit}); pass another --out, or the --max-steps it "
                         "was made with")


def _tables(scores: dict, names: list[str], settings, splits: list[Split]) -> list[dict]:
    """One table per setting that has a row: per model its row (mean, std over splits, and the means of
    the :data:`TRAINING_FIELDS` of its runs), and per-split rows."""
    tables = []
    for setting in _table_order(settings):
        present = [m for m in names if (setting, m) in scores]
        if not present:
            continue  # an outside model's setting not asked for, or no row at all
        rows = []
        for model in present:
            per_split = scores[(setting, model)]  # one score dict per split, in split order
            row = {"model": model}
            for m in METRICS:
                values = np.array([s[m] for s in per_split])
                row[m] = round(float(values.mean()), 2)
                row[f"{m}_std"] = round(float(values.std()), 2)
            row["accuracy_pooled"] = _pooled(per_split)
            if all("training" in s for s in per_split):
                for key in TRAINING_FIELDS:
                    values = [s["training"].get(key) for s in per_split]
                    row[key] = None if None in values else round(float(np.mean(values)), 1)
            rows.append(row)
        split_rows = []
        for i, split in enumerate(splits):
            for model in present:
                score = scores[(setting, model)][i]
                split_rows.append({"split": split.name, "model": model,
                                   **{m: round(score[m], 2) for m in METRICS}, "accuracy_pooled": _pooled([score]),
                                   "n_trials": score["n_trials"], "n_frames": score["n_frames"]})
        tables.append({"setting": setting, "rows": rows, "per_split": split_rows})
    return tables


def _pooled(scores: list[dict]) -> float:
    """Accuracy over the frames of every scored set pooled, in percent (two decimals)."""
    return round(100.0 * sum(s["n_correct"] for s in scores) / sum(s["n_frames"] for s in scores), 2)


def _table_order(settings) -> list[str]:
    """The tables' order: the settings asked for, then the others; the stream table right after ``causal``."""
    order = list(settings) + [s for s in SETTINGS if s not in settings]
    return [t for s in order for t in ((s, STREAM_TABLE) if s == "causal" else (s,))]


def cotraining_line(co: Mapping[str, Any]) -> str:
    """The results.md sentence for a ``cotrain`` record (:func:`evaluate`'s, or its range over seeds)."""
    return (f"Co-training: every run trained beside the {co['trials']} trials of {co['data']}, at a real share "
            f"of {co['real_share']:g} (reached {co['reached'][0]:.2f} to {co['reached'][1]:.2f} of the trial "
            "seconds); outside models on the splits' trials alone.")


def to_markdown(result: dict) -> str:
    """Tables III/IV layout: one table per setting, one row per model, metrics in percent, the pooled
    accuracy, then the runs' mean P1 updates, total updates, best step and training seconds (— for
    outside models); then per split."""
    source = result.get("split_source")
    unit = {"p1": "P1 updates", "updates": "updates"}[result.get("budget_unit", "updates")]
    lines = [f"# Evaluation: {result['protocol']} ({len(result['splits'])} splits, "
             f"{result['max_steps']} {unit} per run)", ""]
    if source:
        lines += [f"Splits: {source if isinstance(source, str) else '; '.join(source)}.", ""]
    lines += [f"Averaging: {result['averaging']}.", ""]
    if result.get("val_fraction"):
        lines += [f"Validation: {result['val_fraction']:g} of each split's training trials; runs scored with "
                  "their best checkpoint.", ""]
    if result.get("cotrain"):
        lines += [cotraining_line(result["cotrain"]), ""]
    training = {"P1 updates": "p1_updates", "updates": "updates", "best step": "best_step", "wall (s)": "wall_s"}
    columns = ["pooled accuracy", *training]
    for table in result["tables"]:
        lines += [f"## {table['setting']}", ""]
        if table["setting"] == STREAM_TABLE:
            lines += ["The causal runs streamed: one pass over each trial, the recurrent state carried from its "
                      "first frame (the `causal` table reads each frame from the t_obs-frame window ending at it).", ""]
        lines += ["| model | " + " | ".join([*METRICS, *columns]) + " |",
                  "|---|" + "---|" * (len(METRICS) + len(columns))]
        for row in table["rows"]:
            cells = [f"{row[m]:.1f} ± {row[m + '_std']:.1f}" for m in METRICS] + [f"{row['accuracy_pooled']:.1f}"]
            cells += ["—" if row.get(k) is None else f"{row[k]:g}" for k in training.values()]
            lines.append(f"| {row['model']} | " + " | ".join(cells) + " |")
        lines.append("")
        if table.get("per_split"):
            lines += [f"### {table['setting']}, per split", "",
                      "| split | model | " + " | ".join(METRICS) + " | pooled accuracy | test trials |",
                      "|---|---|" + "---|" * (len(METRICS) + 2)]
            for row in table["per_split"]:
                cells = [f"{row[m]:.1f}" for m in (*METRICS, "accuracy_pooled")]
                lines.append(f"| {row['split']} | {row['model']} | " + " | ".join(cells) + f" | {row['n_trials']} |")
            lines.append("")
    return "\n".join(lines)
