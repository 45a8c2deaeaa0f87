"""``stise``: one console script, one verb per job.

Every verb has ``--help``, takes a config file (``--config FILE``, JSON) and/or flags (flags win),
writes its resolved config as JSON next to its output, shows a progress bar on long work, and on
bad input exits with status 2 and a one-line message (no traceback), writing nothing;
``STISE_TRACEBACK=1`` shows the traceback instead (a ``ValueError`` may come from a bug, not the input).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco


from generators.fileio import DataError  # noqa: E402
from generators.presets import PRESETS  # noqa: E402
from stisebench import __version__  # noqa: E402
from stisebench.common import CliError, load_config, parse_list, write_resolved  # noqa: E402


# -- verbs -----------------------------------------------------------------------------------------

def _add_generate(sub) -> None:
    p = sub.add_parser("generate", help="generate a dataset (format version 1)",
                       description="Generate a dataset from a spec (JSON) and/or a preset. Rerunning the same "
                                   "command finishes an interrupted run; finished episodes are skipped.")
    p.add_argument("--config", help="dataset spec (JSON); merged over --preset")
    p.add_argument("--preset", choices=list(PRESETS), help="start from a shipped spec")
    p.add_argument("--out", required=True, help="dataset folder to create or finish")
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--executor", choices=["local", "ray"], default="local")
    p.add_argument("--ray-address", help="address of a running Ray cluster (default: start a local one)")
    p.add_argument("--seed", type=int, help="override the spec's seed")
    p.add_argument("--episodes-per-combination", type=int, dest="per_combination",
                   help="override trials.per_combination")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_generate)


def _generate(args) -> int:
    from generators.dataset import write_dataset
    from generators.spec import load_spec

    overrides: dict = {}
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.per_combination is not None:
        overrides["trials"] = {"per_combination": args.per_combination}
    if args.config is None and args.preset is None:
        raise CliError("give a spec with --config FILE or --preset " + "|".join(PRESETS))
    spec = load_spec(args.config, args.preset, overrides)
    out = write_dataset(spec, args.out, workers=args.workers, executor=args.executor,
                        ray_address=args.ray_address, progress=not args.no_progress)
    write_resolved(out, "generate", {"spec": spec.to_dict(), "workers": args.workers, "executor": args.executor})
    print(f"dataset: {out}")
    return 0


def _add_preview(sub) -> None:
    p = sub.add_parser("preview", help="generate one trial and write an image strip and a video of it",
                       description="Run the scripted surgeon once and write a one-episode dataset, "
                                   "strip.png (annotated frames) and preview.mp4 into --out.")
    p.add_argument("--out", required=True, help="folder for the trial and its previews")
    p.add_argument("--config", help="dataset spec (JSON) to take scene/nuisance/image settings from")
    p.add_argument("--technique", default="left_to_right")
    p.add_argument("--surgeon", default="surgeon_c")
    p.add_argument("--throws", type=int, default=1)
    p.add_argument("--duration-scale", type=float, default=0.5, help="scale of the paper's state durations")
    p.add_argument("--size", type=int, default=128, help="image edge in pixels")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_preview)


def _preview(args) -> int:
    from generators.dataset import write_dataset
    from generators.spec import load_spec
    from generators.preview import image_strip, video
    from stisenet.data import open_dataset

    overrides = {"name": "preview", "seed": args.seed,
                 "trials": {"techniques": [args.technique], "surgeons": [args.surgeon], "per_combination": 1,
                            "n_throws": args.throws, "duration_scale": args.duration_scale},
                 "image": {"width": args.size, "height": args.size},
                 "splits": {"by": "random", "val": 0.0, "test": 0.0}}
    spec = load_spec(args.config, None if args.config else "tiny", overrides)
    out = Path(args.out)
    write_dataset(spec, out / "dataset", progress=False)
    ds = open_dataset(out / "dataset")
    g = ds.arrays(ds.ids[0])
    arrays = {k: g[k][:] for k in ("rgb", "state", "time", "events")}
    names = ds.header["event_names"]
    strip = image_strip(arrays, out / "strip.png", n=12, columns=6, event_names=names)
    mp4 = video(arrays, out / "preview.mp4", fps=spec.trials.fps, event_names=names)
    write_resolved(out, "preview", {"spec": spec.to_dict()})
    print(f"trial:  {ds.episode_dir(ds.ids[0])}\nstrip:  {strip}\nvideo:  {mp4}")
    return 0


def _add_sweep(sub) -> None:
    p = sub.add_parser("sweep", help="render the same trials at every level of one nuisance factor",
                       description="One dataset per level of a factor (same episodes, same trajectories; every "
                                   "other nuisance value bit-identical), plus a nominal baseline, and sweep.json.")
    p.add_argument("--config", help="dataset spec (JSON); merged over --preset")
    p.add_argument("--preset", choices=list(PRESETS))
    p.add_argument("--out", required=True)
    p.add_argument("--factor", help="factor to sweep, e.g. light.intensity")
    p.add_argument("--levels", help="comma-separated factor values")
    p.add_argument("--severities", help="comma-separated severities 1..5")
    p.add_argument("--all-factors", action="store_true", help="every factor at --severity S or at each of "
                   "--severities 1,3,5")
    p.add_argument("--severity", type=int)
    p.add_argument("--no-nominal", action="store_true", help="skip the nominal baseline dataset")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--executor", choices=["local", "ray"], default="local")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_sweep)


def _sweep(args) -> int:
    from generators.spec import load_spec
    from generators.sweep import run_sweep

    if args.config is None and args.preset is None:
        raise CliError("give a spec with --config FILE or --preset " + "|".join(PRESETS))
    spec = load_spec(args.config, args.preset)
    out = run_sweep(spec, args.out, factor=args.factor, levels=parse_list(args.levels),
                    severities=parse_list(args.severities, int), all_factors=args.all_factors,
                    severity=args.severity, nominal=not args.no_nominal, workers=args.workers,
                    executor=args.executor, progress=not args.no_progress)
    write_resolved(Path(out), "sweep", {k: v for k, v in vars(args).items() if k != "func"})
    print(f"sweep: {out}/sweep.json")
    return 0


def _add_view(sub) -> None:
    p = sub.add_parser("view", help="a Rerun recording of one episode",
                       description="Log an episode (RGB, mask, depth, kinematics, events, state, camera pose, "
                                   "tooltip paths) to Rerun: save an .rrd (default EPISODE/episode.rrd) or --spawn a viewer.")
    p.add_argument("episode", help="episode folder, DATASET/episodes/<id>")
    p.add_argument("--out", help="recording file (.rrd)")
    p.add_argument("--spawn", action="store_true", help="open the Rerun viewer (needs a display)")
    p.set_defaults(func=_view)


def _view(args) -> int:
    from generators.view import log_episode

    if args.out is not None and not args.out.endswith(".rrd"):
        raise CliError(f"--out {args.out}: a Rerun recording is written as FILE.rrd")
    path = log_episode(args.episode, args.out, spawn=args.spawn)
    if path is not None:
        print(f"recording: {path}  (open it with: rerun {path})")
    return 0


def _add_export(sub) -> None:
    p = sub.add_parser("export", help="export episodes to other formats")
    what = p.add_subparsers(dest="what", required=True, metavar="FORMAT")
    v = what.add_parser("video", help="an MP4 of one episode with the state overlaid")
    v.add_argument("episode", help="episode folder, DATASET/episodes/<id>")
    v.add_argument("--out", required=True, help="video file (.mp4)")
    v.set_defaults(func=_export_video)
    from stisebench.verbs_export import add_export_jigsaws

    add_export_jigsaws(what)
    lr = what.add_parser("lerobot", help="a LeRobotDataset (v3.0: parquet frames, MP4 video, meta/)",
                         description="Write a generated dataset as a LeRobotDataset that lerobot's LeRobotDataset "
                                     "(root=OUT) reads: kinematics as observation.state, the RGB as the video "
                                     "observation.images.endoscope, surgical_state, events and technique as "
                                     "features (docs/interop.md). OUT must be new or empty.")
    mt = what.add_parser("mstcn", help="features/groundTruth/mapping/splits for MS-TCN and ASFormer",
                         description="Write a generated dataset in the MS-TCN / ASFormer data layout: "
                                     "features/<trial>.npy (D, T), groundTruth/<trial>.txt, mapping.txt and "
                                     "splits/{train,test}.split1.bundle (docs/interop.md). OUT must be new or empty.")
    mt.add_argument("--features", choices=["kinematics", "visual"],
                    help="per-frame features: the kinematics columns (default) or a colour-grid image descriptor")
    for p, func in ((lr, _export_lerobot), (mt, _export_mstcn)):
        p.add_argument("--config", help="export parameters (JSON object with data, out[, features]); flags win")
        p.add_argument("--data", help="dataset folder (written by stise generate)")
        p.add_argument("--out", help="output folder (new or empty)")
        p.add_argument("--no-progress", action="store_true", help="no progress bar")
        p.set_defaults(func=func)


def _export_video(args) -> int:
    from generators.view import export_video

    if not args.out.endswith(".mp4"):
        raise CliError(f"--out {args.out}: the video is written as FILE.mp4")
    print(f"video: {export_video(args.episode, args.out)}")
    return 0


def _export_params(args, defaults: dict) -> dict:
    """``--config`` merged under the flags; ``data`` and ``out`` must end up given."""
    cfg = load_config(args.config)
    known = {"data", "out", *defaults}
    unknown = sorted(set(cfg) - known)
    if unknown:
        raise CliError(f"unknown key(s) {unknown} in {args.config}; known: {sorted(known)}")
    params = dict(defaults, **cfg)
    params.update({k: getattr(args, k) for k in known if getattr(args, k, None) is not None})
    for key in ("data", "out"):
        if not params.get(key):
            raise CliError(f"give --{key} (or '{key}' in --config)")
    return params


def _export_lerobot(args) -> int:
    from generators.export_lerobot import export_lerobot

    p = _export_params(args, {})
    print(f"lerobot: {export_lerobot(p['data'], p['out'], progress=not args.no_progress)}")
    return 0


def _export_mstcn(args) -> int:
    from generators.export_mstcn import export_mstcn

    p = _export_params(args, {"features": "kinematics"})
    print(f"mstcn: {export_mstcn(p['data'], p['out'], features=p['features'], progress=not args.no_progress)}")
    return 0


def _verbs():
    from stisebench.verbs_demo import add_demo
    from stisebench.verbs_eval import add_cluster, add_report, add_robustness
    from stisebench.verbs_evaluate import add_evaluate
    from stisebench.verbs_finetune import add_finetune
    from stisebench.verbs_shift import add_shift
    from stisebench.verbs_suite import add_suite
    from stisebench.verbs_train import add_train

    # the pipeline's order (docs/cli.md), then the extra preview
    return (_add_generate, _add_sweep, _add_view, _add_export, add_cluster, add_train, add_finetune,
            add_evaluate, add_robustness, add_shift, add_suite, add_report, add_demo, _add_preview)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="stise", description=__doc__.split("\n\n")[0])
    ap.add_argument("--version", action="version", version=f"stise {__version__}")
    sub = ap.add_subparsers(dest="verb", required=True, metavar="VERB")
    for add in _verbs():
        add(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CliError, DataError, ValueError, FileNotFoundError, PermissionError) as e:  # DataError: bad stored data
        if os.environ.get("STISE_TRACEBACK"):  # a ValueError may be a bug, not bad input: show where it rose
            raise
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"stise {args.verb}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"stise {args.verb}: interrupted; rerun the same command to continue", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
