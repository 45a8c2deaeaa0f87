"""Sim-pretraining then real fine-tuning on JIGSAWS against training from scratch, and a data-efficiency curve.

Every model is kinematics-only (JIGSAWS logs no events; both PSMs, the 26 features the simulator
also records), causal, with the same recipe (``RECIPE``) and the same budget: ``--steps``
updates on real data, whether it starts from scratch or from the sim-pretrained weights (the
pretraining's ``--pretrain-steps`` come on top, on sim data only). Fine-tuning initialises every
layer from the pretrained run and maps its state read-out to the gestures through the G <-> S
map (``stise finetune --head map``). Scores: frame accuracy, edit, F1@{10,25,50} per test trial,
then the mean over trials (``eval.metrics.score_trials``).

``--models`` picks the models compared with scratch (default ``scratch,sim-pretrained``):
``co-trained`` trains from scratch on the real trials mixed with the simulated ones, relabelled into
the gestures through the same map (:func:`stisenet.transfer.to_vocabulary`), the real
trials repeated so that about ``--real-share`` of the windows are real
(:func:`stisenet.transfer.cotraining_mix`); it gets ``--steps`` / ``--real-share``
updates, so that it samples as many real windows as the other models (the simulated updates, fewer
than the pretraining's, come on top). ``scratch-long`` is the control for those extra updates: from
scratch on the real trials alone with co-trained's update count; the row "co-trained - scratch-long"
(paired by seed) is what the simulated trials add. ``pretrained-co-trained`` does both: it starts from
the sim-pretrained weights (as ``sim-pretrained``) and is then co-trained (as ``co-trained``, the same
mix and update count); its rows against scratch-long, co-trained and sim-pretrained, where those are
run too, are what the pretraining and the co-training add to each other.

Two measurements, each for seeds 0, 1, 2 (the seed draws the trial subset, the initialisation,
the data order and the sim dataset's pretraining run):

- **data efficiency**: leave one user out over the users available; from the other users'
  trials, a seeded random subset of 1, 2, 4, 8 or all of them trains the model, which is tested
  on the held-out user's trials. Per point: mean over splits, then mean ± std over seeds.
- **users**: train on 2 users (every trial of theirs, test on the third: the "all" point of the
  curve) and on 1 user (test on the other two), as mean ± std over seeds of the mean over splits.

results.json also keeps every seed's accuracy (``per_seed_accuracy``: measure -> model -> point -> a
list in seed order), so runs of two settings can be paired by seed. A "gain" row is a model's
accuracy minus scratch's: the difference of the means, then, paired seed by seed (the same seed draws
the same trials and data order for both), its std and 95 % interval (:func:`eval.seeds.mean_ci`);
results.json keeps them as ``gains``: model (or "co-trained - scratch-long") -> measure -> point -> [mean,
std, 95 % half-width].

    python experiments/sim2real_jigsaws.py --jigsaws /path/to/JIGSAWS/Suturing --out runs/sim2real

``--config FILE`` adds TrainConfig fields to RECIPE for every run (pretraining included), e.g.
``{"model": {"n_kin": 64, "t_obs": 40}}``; ``--finetune-config FILE`` adds fields to the runs that start
from the sim-pretrained weights only, e.g. ``{"freeze": ["extractors.kin"]}`` (the pretrained kinematic
extractor kept fixed while the rest is tuned on the real trials); ``--name`` names the result files it copies.

``--kin-frame camera`` adds ``"kin_frame": "camera"`` to the recipe: the simulated PSM kinematics
are re-expressed in the endoscope's camera frame with JIGSAWS' apparent axis conventions
(:func:`stisenet.windows.camera_frame_kinematics`; the simulator records the world frame, JIGSAWS
the PSMs relative to the endoscope, which passes unchanged), so that sim and real motions share
axes. The simulated trials are then generated with their camera poses (``SIM_SPEC_CAMERA``), and
the results go to ``sim2real_jigsaws-camera.*``. ``--measure users`` runs only the 1- and 2-user
comparison (no curve).

``--jigsaws`` defaults to ``$STISE_JIGSAWS_SAMPLE/Suturing``, else ``data/jigsaws-sample/Suturing``.
Writes OUT/results.{json,md}, OUT/curves.json (drawn by ``stise report OUT``) and OUT/data_efficiency.png,
and copies them to experiments/results/sim2real_jigsaws.* . Every run resumes when the script is rerun;
OUT/setup.json keeps the recipe and budgets, and a rerun with others into the same OUT is refused.
Seeds can run side by side: ``--only-seeds 0`` and ``--only-seeds 1,2`` in two calls, then one call
without it, which reads their runs and writes the results.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import sys
import time
from pathlib import Path

import numpy as np

from eval.metrics import score_trials
from eval.seeds import machine, mean_ci
from jigsaws_accuracy import DEFAULT_JIGSAWS, _merge  # experiments/jigsaws_accuracy.py: a recipe plus fields, "model" merged
from stisebench.cli import main as stise
from stisenet.transfer import cotraining_mix, head_map, to_vocabulary
from stisenet.config import StiseNetConfig
from stisenet.data import open_dataset
from stisenet.run import load_run
from stisenet.runconfig import TrainConfig
from stisenet.train import check_module_names, train
from stisenet.windows import KIN_FRAMES, POSE_ONLY_IMAGE

#: The simulated kinematics pretrained on: experiments/kinematics_gap.py's spec (sensor noise and the
#: per-trial style variation drawn at random) with three trials per technique x surgeon (45) instead
#: of one (``--sim runs/kinematics_gap/sim`` pretrains on that 15-trial dataset instead).
SIM_SPEC = {"name": "sim2real", "seed": 11,
            "trials": {"per_combination": 3, "n_throws": 2, "duration_scale": 1.0},
            "image": {"modalities": []}, "nuisance": {"kinematics.noise": "random", "surgeon.variation": "random"},
            "splits": {"by": "random", "val": 0.1, "test": 0.0}}
#: With ``--kin-frame camera``: the same trials with the endoscope's pose recorded, which a dataset
#: stores only when it renders (``camera_T_world``); the cheapest rendering, 16 x 16 masks, is
#: made for it and not read. Rendering changes no kinematics (the same seed gives the same rows).
SIM_SPEC_CAMERA = SIM_SPEC | {"name": "sim2real-camera", "image": POSE_ONLY_IMAGE}
#: The training recipe of every run, pretraining included (TrainConfig fields; the steps of
#: experiments/results/jigsaws_accuracy.md that apply to the PSM-only inputs the simulator also records:
#: causal centring and the kinematic augmentation, whose per-window gain and offset also stand for
#: the workspace and scale differences between simulated and real trials). That table's later steps
#: (a 64-wide kinematic LSTM, 4 s windows, class balance, learning rate 3e-3) are not in it: the
#: committed sim2real results were measured without them, except sim2real_jigsaws-camera-users-recipe2,
#: which adds them with ``--config experiments/configs/jigsaws-recipe-psm.json``.
RECIPE = {"kin_center": "causal", "kin_noise": 0.2, "kin_scale": 0.2, "kin_offset": 0.2, "model": {}}
SIZES = (1, 2, 4, 8, "all")
MODELS = ("scratch", "sim-pretrained", "co-trained", "scratch-long", "pretrained-co-trained")
PRETRAINED = ("sim-pretrained", "pretrained-co-trained")  # start from the sim-pretrained weights
COTRAINED = ("co-trained", "pretrained-co-trained")  # train on the real trials mixed with the simulated ones
METRICS = ("accuracy", "edit", "f1@10", "f1@25", "f1@50")


def _recipe(args, fields: dict | None = None) -> dict:
    """RECIPE with ``--config``'s fields (or ``fields``) added (their ``model`` fields merged into RECIPE's),
    and ``kin_frame`` where ``--kin-frame`` names another frame than the recorded one."""
    recipe = _merge(RECIPE, (args.config_fields if fields is None else fields) or {})
    return recipe if args.kin_frame == "recorded" else {**recipe, "kin_frame": args.kin_frame}


def _config(seed: int, recipe: dict, **fields) -> TrainConfig:
    model = StiseNetConfig.from_dict({"variant": "na", "modalities": ["kin"], "causal": True, **recipe["model"]})
    return TrainConfig(**{**recipe, "model": model, "seed": seed, **fields})


def _run(out: Path, trials, test, steps: int, seed: int, pretrained: Path | None, recipe: dict,
         finetune: dict | None = None) -> dict:
    """Train (scratch, or fine-tune from ``pretrained`` with ``finetune``'s fields added to ``recipe``) on
    ``trials`` and score on ``test``; cached in scores.json."""
    done = out / "scores.json"
    if done.exists():
        return json.loads(done.read_text())
    extra = {}
    if pretrained is not None:
        source = json.loads((pretrained / "config.json").read_text())["state_names"]
        extra = {"init_from": str(pretrained.resolve()), "head_map": head_map(source, list(trials[0].state_names))}
        recipe = _merge(recipe, finetune or {})
    train(_config(seed, recipe, **extra), trials, None, out, max_steps=steps, progress=False)
    model = load_run(out)
    scores = score_trials([model.predict_trial(t) for t in test], [t.state for t in test])
    done.write_text(json.dumps(scores))
    return scores


def _subset(pool, size, seed: int):
    """A seeded random subset of ``size`` trials of ``pool`` (all of them for "all"), in pool order."""
    if size == "all" or size >= len(pool):
        return list(pool)
    keep = set(np.random.default_rng(seed).choice(len(pool), size, replace=False).tolist())
    return [t for i, t in enumerate(pool) if i in keep]


def _mean_std(values) -> list[float]:
    return [round(float(np.mean(values)), 2), round(float(np.std(values)), 2)]


def _pretrain(out: Path, sim_trials, steps: int, seed: int, recipe: dict) -> Path:
    folder = out / f"pretrained-seed{seed}"
    train(_config(seed, recipe), sim_trials, None, folder, max_steps=steps, progress=False)
    return folder


def _measure(args, out: Path, trials, sim_trials) -> dict:
    users = sorted({t.meta["surgeon"] for t in trials})
    curve: dict = {name: {} for name in args.models}
    by_users: dict = {name: {} for name in args.models}
    recipe = _recipe(args)
    sim_gestures = ([to_vocabulary(t, list(trials[0].state_names)) for t in sim_trials]
                    if set(COTRAINED) & set(args.models) else [])
    shares = []  # the real share every co-trained run reaches

    def run(name: str, folder: Path, train_trials, test, seed: int, pre: Path | None) -> dict:
        if name == "scratch-long":
            return _run(folder, train_trials, test, args.cotrain_steps, seed, None, recipe)
        start = pre if name in PRETRAINED else None
        if name not in COTRAINED:
            return _run(folder, train_trials, test, args.steps, seed, start, recipe, args.finetune_fields)
        mixed, share = cotraining_mix(train_trials, sim_gestures, args.real_share)
        shares.append(share)
        return _run(folder, mixed, test, args.cotrain_steps, seed, start, recipe, args.finetune_fields)

    for seed in _seeds(args):
        pre = _pretrain(out, sim_trials, args.pretrain_steps, seed, recipe) if set(PRETRAINED) & set(args.models) else None
        for name in args.models:
            for size in (SIZES if args.measure == "all" else ("all",)):
                per_split = []
                for u in users:
                    pool = [t for t in trials if t.meta["surgeon"] != u]
                    test = [t for t in trials if t.meta["surgeon"] == u]
                    folder = out / name / f"seed{seed}" / f"test-{u}" / f"n-{size}"
                    per_split.append(run(name, folder, _subset(pool, size, seed), test, seed, pre))
                curve[name].setdefault(str(size), []).append({m: np.mean([s[m] for s in per_split]) for m in METRICS})
            per_user = []
            for u in users:  # train on one user, test on the others
                folder = out / name / f"seed{seed}" / f"train-{u}"
                per_user.append(run(name, folder, [t for t in trials if t.meta["surgeon"] == u],
                                    [t for t in trials if t.meta["surgeon"] != u], seed, pre))
            by_users[name].setdefault("1", []).append({m: np.mean([s[m] for s in per_user]) for m in METRICS})
            by_users[name].setdefault(str(len(users) - 1), []).append(curve[name]["all"][-1])
    gains = {_gain_label(name, ref): {key: {k: mean_ci([p["accuracy"] - s["accuracy"] for p, s in zip(d[name][k], d[ref][k])])
                                            for k in d["scratch"]} for key, d in (("curve", curve), ("by_users", by_users))}
             for name, ref in _pairs(args.models)}
    per_seed = {key: {n: {k: [round(float(c["accuracy"]), 2) for c in v] for k, v in by_model.items()}
                      for n, by_model in d.items()} for key, d in (("curve", curve), ("by_users", by_users))}
    res = {"users": users, "models": list(args.models), "curve": _summarise(curve), "by_users": _summarise(by_users),
           "gains": gains, "per_seed_accuracy": per_seed}
    if shares:
        res["real_share_reached"] = [round(min(shares), 3), round(max(shares), 3)]
    return res


def _pairs(models) -> list[tuple[str, str]]:
    """(model, reference) of every gain row: each model against scratch, each co-trained model against
    scratch-long (the update control), and pretrained-co-trained against co-trained and sim-pretrained."""
    extra = [(name, ref) for name, ref in (("co-trained", "scratch-long"), ("pretrained-co-trained", "scratch-long"),
                                           ("pretrained-co-trained", "co-trained"),
                                           ("pretrained-co-trained", "sim-pretrained")) if {name, ref} <= set(models)]
    return [(name, "scratch") for name in models[1:]] + extra


def _gain_label(name: str, ref: str) -> str:
    return name if ref == "scratch" else f"{name} - {ref}"


@contextlib.contextmanager
def _locked(path: Path):
    """An exclusive lock on ``path``.lock for the block (calls running side by side share ``path``)."""
    with open(path.parent / f"{path.name}.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        yield


def _seeds(args) -> list[int]:
    """The seeds this call trains: ``--only-seeds`` where given, else 0 .. ``--seeds`` - 1."""
    if args.only_seeds is None:
        return list(range(args.seeds))
    return [int(s) for s in args.only_seeds.split(",")]


def _summarise(cells: dict) -> dict:
    """model -> key -> metric -> [mean, std] over seeds."""
    return {n: {k: {m: _mean_std([s[m] for s in v]) for m in METRICS} for k, v in d.items()} for n, d in cells.items()}


def _markdown(res: dict) -> str:
    models = res["models"]
    sim = (f"{res['n_sim_trials']} simulated trials (generator {res['generator_version']}, PSM kinematics "
           f"{'relative to the endoscope' if res['recipe'].get('kin_frame') == 'camera' else 'in the world frame'})")
    others = models[1:]
    title = (f"{', '.join(others[:-1]) + ' and ' if others[:-1] else ''}{others[-1]} vs scratch".capitalize()
             if others else "Scratch")
    lines = [f"# {title} on JIGSAWS (users {', '.join(res['users'])})", "",
             f"`{res['command']}`", "",
             f"Kinematics-only NA, causal, both PSMs, recipe `{json.dumps(res['recipe'])}`; {res['steps']} updates on "
             f"real data per run (the same from scratch and when fine-tuning); "
             + (f"pretraining {res['pretrain_steps']} updates on {sim}. " if set(PRETRAINED) & set(models)
                else f"the simulated data: {sim}. ")
             + (f"Runs from the pretrained weights add `{json.dumps(res['finetune'])}` to the recipe. "
                if res.get("finetune") else "")
             + (f"Co-trained: {res['cotrain_steps']} updates on the real trials mixed with the simulated ones, "
                f"relabelled into gestures, at a real share of {res['real_share']} (reached: "
                f"{res['real_share_reached'][0]:.2f} to {res['real_share_reached'][1]:.2f} of the trial seconds)"
                + ("; pretrained-co-trained the same, from the pretrained weights" if "pretrained-co-trained" in models
                   else "") + ". " if set(COTRAINED) & set(models) else "")
             + (f"Scratch-long: from scratch on the real trials alone, {res['cotrain_steps']} updates. "
                if "scratch-long" in models else "")
             + f"Seeds {list(range(res['seeds']))}: mean ± std over seeds; gains paired by seed. Wall time {res['wall_s'] / 60:.1f} min, summed over its calls, "
             f"on {res['machine']}.", ""]
    sections = (("Training users", "by_users", "users"), ("Data efficiency", "curve", "trials"))
    for title, key, label in sections[:1] if list(res["curve"]["scratch"]) == ["all"] else sections:
        lines += [f"## {title}", "", f"| {label} | model | accuracy | edit | F1@10 | F1@25 | F1@50 |",
                  "|---|---|---|---|---|---|---|"]
        for k in res[key]["scratch"]:
            for name in models:
                cell = res[key][name][k]
                lines.append(f"| {k} | {name} | " + " | ".join(f"{cell[m][0]:.1f} ± {cell[m][1]:.1f}" for m in METRICS)
                             + " |")
            for name, ref in _pairs(models):
                gain = res[key][name][k]["accuracy"][0] - res[key][ref][k]["accuracy"][0]
                paired = res["gains"][_gain_label(name, ref)][key][k]  # [mean, std, 95 % half-width] per seed
                interval = "" if paired[2] is None else (
                    f" ± {paired[1]:.1f} (95 % CI {paired[0] - paired[2]:+.1f} to {paired[0] + paired[2]:+.1f})")
                label = f"gain, {name}" if ref == "scratch" else f"{name} − {ref}"
                lines.append(f"| {k} | {label} | {gain:+.1f}{interval} | | | | |")
        lines.append("")
    return "\n".join(lines)


def _curves(res: dict) -> dict:
    """The data-efficiency curve in the report's curves.json layout (eval.report)."""
    sizes = list(res["curve"]["scratch"])
    n_all = res["n_train_trials_all"]
    x = [n_all if k == "all" else int(k) for k in sizes]
    return {"curves": [{"title": "Data efficiency on JIGSAWS: accuracy against real training trials",
                        "x_label": "real training trials (per split)", "y_label": "frame accuracy (%)",
                        "x_log": True,
                        "series": [{"name": name, "x": x, "y": [res["curve"][name][k]["accuracy"][0] for k in sizes],
                                    "y_std": [res["curve"][name][k]["accuracy"][1] for k in sizes]}
                                   for name in res["models"]]}]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jigsaws", default=str(DEFAULT_JIGSAWS),
                    help=f"JIGSAWS task folder, e.g. .../Suturing (default {DEFAULT_JIGSAWS})")
    ap.add_argument("--out", default="runs/sim2real")
    ap.add_argument("--steps", type=int, default=600, help="updates of every run on real data")
    ap.add_argument("--pretrain-steps", type=int, default=3000, help="updates of the pretraining on sim data")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--workers", type=int, default=1, help="generation worker processes")
    ap.add_argument("--only-seeds", help="comma-separated seeds to train, writing no results (to run seeds side by "
                    "side in separate calls; a last call without it then reads them all)")
    ap.add_argument("--sim", help="an existing kinematics dataset of ours to pretrain on (default: generate "
                    "SIM_SPEC into OUT/sim)")
    ap.add_argument("--kin-frame", choices=KIN_FRAMES, default="recorded",
                    help="frame of the kinematics (TrainConfig.kin_frame, module notes; default: as recorded)")
    ap.add_argument("--measure", choices=("all", "users"), default="all",
                    help="all: the data-efficiency curve and the 1- and 2-user comparison; users: only the latter")
    ap.add_argument("--models", default="scratch,sim-pretrained",
                    help=f"comma-separated models, scratch first (of {', '.join(MODELS)}; module notes)")
    ap.add_argument("--real-share", type=float, default=0.5,
                    help="co-trained: the share of real windows in its training mix (default 0.5)")
    ap.add_argument("--config", help="JSON file of TrainConfig fields added to RECIPE for every run, pretraining "
                    "included (its \"model\" fields merged into RECIPE's)")
    ap.add_argument("--finetune-config", help="JSON file of TrainConfig fields added for the runs that start from "
                    "the sim-pretrained weights only, e.g. {\"freeze\": [\"extractors.kin\"]}")
    ap.add_argument("--name", help="file name (without suffix) of the copies under experiments/results/ (default: "
                    "sim2real_jigsaws, then -<kin-frame> unless recorded, then -users with --measure users)")
    args = ap.parse_args()
    args.models = [m.strip() for m in args.models.split(",") if m.strip()]
    wrong = next((why for bad, why in (
        (not set(args.models) <= set(MODELS), f"{', '.join(sorted(set(args.models) - set(MODELS)))} is no model"),
        (len(set(args.models)) != len(args.models), "a model is listed twice"),
        (args.models[:1] != ["scratch"], "scratch must come first")) if bad), None)
    if wrong:
        print(f"error: --models {','.join(args.models)!r}: {wrong}; list models of {', '.join(MODELS)}, "
              "scratch first, e.g. scratch,co-trained", file=sys.stderr)
        raise SystemExit(2)
    if not 0 < args.real_share < 1:
        print(f"error: --real-share {args.real_share}: pass a share in (0, 1), e.g. 0.5", file=sys.stderr)
        raise SystemExit(2)
    args.cotrain_steps = round(args.steps / args.real_share)  # co-trained's and scratch-long's: as many real windows
    args.config_fields = _fields(args, "config", lambda fields: _recipe(args, fields))  # --config's fields, read once
    args.finetune_fields = _fields(args, "finetune_config",  # checked as a fine-tuning run's (init_from set)
                                   lambda fields: {**_merge(_recipe(args), fields), "init_from": "the pretrained run"})
    if args.finetune_fields is not None and not set(PRETRAINED) & set(args.models):
        print(f"error: --finetune-config {args.finetune_config}: no model of --models starts from the pretrained "
              f"weights; add one of {', '.join(PRETRAINED)} or leave it out", file=sys.stderr)
        raise SystemExit(2)
    if args.name is not None and (not args.name or "/" in args.name or args.name.startswith(".")):
        print(f"error: --name {args.name!r} is not a plain file name; pass e.g. sim2real_jigsaws-mine", file=sys.stderr)
        raise SystemExit(2)
    if not Path(args.jigsaws, "kinematics").is_dir():
        print(f"error: --jigsaws {args.jigsaws} is not a JIGSAWS task folder (no kinematics/); pass your "
              f"copy's Suturing folder, or set STISE_JIGSAWS_SAMPLE to the folder that holds it", file=sys.stderr)
        raise SystemExit(2)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    setup = {"recipe": _recipe(args), "steps": args.steps, "pretrain_steps": args.pretrain_steps, "sim": args.sim}
    if {*COTRAINED, "scratch-long"} & set(args.models):
        setup["real_share"] = args.real_share
    if set(PRETRAINED) & set(args.models):
        setup["finetune"] = args.finetune_fields or {}
    stored = out / "setup.json"
    before = json.loads(stored.read_text()) if stored.exists() else {}
    if "finetune" not in before and any((out / m).is_dir() for m in PRETRAINED):
        before["finetune"] = {}  # runs from the pretrained weights made before the option: without it
    differ = [k for k, v in setup.items() if k in before and before[k] != v]  # a key only one side has: runs it never made
    if differ:
        print(f"error: {out} holds runs of another setup (its {', '.join(differ)}: "
              f"{json.dumps({k: before[k] for k in differ})}); pass another --out or the same recipe and budgets",
              file=sys.stderr)
        raise SystemExit(2)
    stored.write_text(json.dumps(before | setup))
    start = time.perf_counter()
    sim_dir = Path(args.sim) if args.sim else out / "sim"
    if not args.sim:
        spec = out / "sim_spec.json"
        spec.write_text(json.dumps(SIM_SPEC_CAMERA if args.kin_frame == "camera" else SIM_SPEC))
        with _locked(sim_dir):  # calls side by side: one generates, the others then find it done
            if stise(["generate", "--config", str(spec), "--out", str(sim_dir), "--workers", str(args.workers),
                      "--no-progress"]) != 0:
                raise SystemExit("failed: stise generate")
    sim = open_dataset(sim_dir)
    trials = list(open_dataset(f"jigsaws:{args.jigsaws}"))
    res = _measure(args, out, trials, list(sim))
    timing = out / "wall.json"  # seconds summed over every call (side-by-side calls add theirs)
    with _locked(timing):
        wall = (json.loads(timing.read_text())["wall_s"] if timing.exists() else 0.0) + time.perf_counter() - start
        timing.write_text(json.dumps({"wall_s": wall}))
    if args.only_seeds is not None:
        print(f"seeds {args.only_seeds} done; rerun without --only-seeds to write the results")
        return
    users = res["users"]
    if {*COTRAINED, "scratch-long"} & set(args.models):
        res |= {"real_share": args.real_share, "cotrain_steps": args.cotrain_steps}
    if args.finetune_fields is not None:
        res["finetune"] = args.finetune_fields
    res |= {"steps": args.steps, "pretrain_steps": args.pretrain_steps, "seeds": args.seeds, "recipe": _recipe(args),
            "n_sim_trials": len(sim), "generator_version": json.loads((sim_dir / "dataset.json").read_text())
            .get("generator_version"), "n_train_trials_all": min(sum(t.meta["surgeon"] != u for t in trials) for u in users),
            "command": "python experiments/sim2real_jigsaws.py " + " ".join(sys.argv[1:]),
            "machine": machine()}
    res["wall_s"] = wall
    text = _markdown(res)
    curves = _curves(res)
    results_dir = Path(__file__).parent / "results"
    stem = args.name or "sim2real_jigsaws" + ("" if args.kin_frame == "recorded" else f"-{args.kin_frame}") + (
        "" if args.measure == "all" else f"-{args.measure}")
    for folder in (out, results_dir):
        (folder / ("results.json" if folder == out else f"{stem}.json")).write_text(json.dumps(res, indent=1))
        (folder / ("results.md" if folder == out else f"{stem}.md")).write_text(text)
    if args.measure == "all":
        (out / "curves.json").write_text(json.dumps(curves, indent=1))
        _plot(curves, results_dir / ("sim2real_data_efficiency.png" if stem == "sim2real_jigsaws"
                                     else f"{stem}_data_efficiency.png"))
    print(text)


def _fields(args, name: str, recipe) -> dict | None:
    """The TrainConfig fields of the JSON file that option ``name`` names (None without it), checked by
    TrainConfig itself on ``recipe(fields)``, the recipe its runs will train with, before any work; a bad
    file exits 2 with a one-line error."""
    path = getattr(args, name)
    if not path:
        return None
    flag = "--" + name.replace("_", "-")
    try:
        fields = json.loads(Path(path).read_text())
        if not isinstance(fields, dict) or not isinstance(fields.get("model", {}), dict):
            raise ValueError("not a JSON object of TrainConfig fields")
        check_module_names(_config(0, recipe(fields)))  # the freeze/reinit names, as stise train checks them
    except (OSError, ValueError, TypeError) as e:
        print(f"error: {flag} {path}: {e}; pass a JSON object of TrainConfig fields, e.g. "
              '{"model": {"t_obs": 40}}', file=sys.stderr)
        raise SystemExit(2)
    return fields


def _plot(curves: dict, path: Path) -> None:
    from eval.report import draw_curve

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.4))
    draw_curve(ax, curves["curves"][0])
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
