"""``stise finetune``: sim-pretraining then real fine-tuning.

::

    stise finetune --pretrained RUN --data jigsaws:PATH --out RUN2 [--head map|reinit|keep]
                   [--freeze extractors.kin,E] [--users B,C] [--max-steps N] [every stise train flag]

The model takes the pretrained run's architecture (variant, causality, modalities, sizes) and its
weights (``TrainConfig.init_from``); the kinematic normaliser is refitted on the new training
trials. When the state vocabularies differ (our S1-S11 against JIGSAWS' G1-G15), the read-out is
initialised through the documented native -> JIGSAWS map of :mod:`generators.states`
(``--head map``: each gesture's weights are the mean of the states that map to it; gestures no
state maps to start fresh), or afresh (``--head reinit``). ``--freeze`` keeps P1 modules fixed.
The kinematic frame (``kin_frame``) is the pretrained run's unless the config or ``--kin-frame``
names one: a run pretrained on simulated kinematics turned into the endoscope's frame
(``camera``) reads JIGSAWS, which is recorded relative to the endoscope, unchanged.
JIGSAWS has no events: pretrain kinematics-only (``stise train --modalities kin``) to fine-tune on
it.
"""

from __future__ import annotations

import json
from pathlib import Path

from stisebench.common import CliError, load_config
from stisenet.transfer import head_map


def add_finetune(sub) -> None:
    from stisebench.verbs_train import add_train_arguments

    p = sub.add_parser("finetune", help="fine-tune a (sim-)pretrained run on other data, e.g. JIGSAWS",
                       description=__doc__.split("\n\n")[2].replace("``", ""))
    add_train_arguments(p)
    p.add_argument("--pretrained", required=True, metavar="RUN", help="the pretrained training run")
    p.add_argument("--head", choices=["map", "reinit", "keep"], default="map",
                   help="read-out initialisation when the state vocabularies differ (default map)")
    p.add_argument("--freeze", metavar="LIST", help="comma-separated P1 modules to keep fixed, e.g. extractors.kin")
    p.add_argument("--reinit", metavar="LIST",
                   help="comma-separated P1 modules to start afresh instead of from the pretrained weights, e.g. extractors.kin")
    p.set_defaults(func=run_finetune)


def run_finetune(args) -> int:
    from stisebench.verbs_train import run_train
    from stisenet.data import open_dataset

    pre = Path(args.pretrained)
    if not (pre / "config.json").is_file():
        raise CliError(f"--pretrained {pre}: not a training run (no config.json)")
    run_cfg = json.loads((pre / "config.json").read_text())
    model = {k: v for k, v in run_cfg["train"]["model"].items()
             if k not in ("n_classes", "kin_dim", "evt_dim", "n_techniques")}
    if args.variant is not None and args.variant != model["variant"]:
        raise CliError(f"--variant {args.variant}: the pretrained run is {model['variant']}; drop --variant")
    if args.modalities is not None:
        raise CliError("--modalities: fine-tuning keeps the pretrained run's modalities "
                       f"({','.join(model['modalities'])})")
    try:
        trials = open_dataset(args.data)
        first = trials[0] if len(trials) else None
    except (ValueError, OSError) as e:
        raise CliError(f"--data {args.data}: {str(e).splitlines()[0]}") from None
    if first is None:
        raise CliError(f"--data {args.data}: no trials")
    if "evt" in model["modalities"] and first.events is None:
        raise CliError(f"the pretrained run reads events, which {args.data} lacks; pretrain with --modalities kin")
    source_names, target_names = list(run_cfg["state_names"]), list(first.state_names)
    if source_names == target_names:
        mapping = None if args.head != "reinit" else {}
    elif args.head == "keep":
        raise CliError("--head keep: the data's states differ from the pretrained run's; use --head map or reinit")
    else:
        mapping = head_map(source_names, target_names) if args.head == "map" else {}
    config = load_config(args.config)
    config = {"kin_frame": run_cfg["train"].get("kin_frame", "recorded"), **config,
              "model": {**model, **config.get("model", {})}, "init_from": str(pre.resolve()),
              "head_map": mapping,
              "freeze": [m.strip() for m in (args.freeze or "").split(",") if m.strip()],
              "reinit": [m.strip() for m in (args.reinit or "").split(",") if m.strip()]}
    if args.causal is None:
        args.causal = model["causal"]
    return run_train(args, config=config)
