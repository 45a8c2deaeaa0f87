"""Diagnostic probes of the encoder question: is it E that costs StiseNet the held-out vertical technique?

Runs one ``stise`` command with the model patched in this process only (nothing in the package
changes). ``--probe`` picks the patch:

- ``frozen-random``: E's map to e1 keeps its random start and is not trained;
- ``frozen-identity``: the same, started at the identity (e1 = tanh(H), padded with zeros);
- ``frozen-identity-linear``: the same without the tanh: e1 = [H, 0], so M reads H, as NA's does;
- ``na-tanh``: NA with M reading tanh(H);
- ``na-init-like-no``: NA, built after a throw-away encoder, so the random draws before M are a
  "no" model's;
- ``m-init:K``: NA with its estimator M (LSTM and read-out) re-initialised from a generator
  seeded with K; everything else (extractors' start, data order) is the run seed's.

Used with the ``no`` model and the E-only config (beta = gamma = delta = 0; experiments/seeds.py's
``E_ONLY``) for the ``frozen-*`` probes and the ``na`` model for the others, e.g.::

    python experiments/encoder_probe.py --probe frozen-identity-linear -- evaluate --data runs/recipes/data \\
        --protocol held_out_technique --models no --modalities kin,evt --settings causal --max-steps 300 \\
        --seed 0 --config e-only.json --out runs/probes/fil

The results are in experiments/results/recipes_followup.md (fourth follow-up).
"""

from __future__ import annotations

import argparse
import sys

import torch

import stisenet.model as model

PROBES = ("frozen-random", "frozen-identity", "frozen-identity-linear", "na-tanh", "na-init-like-no", "m-init:K")


def _patch_encoder(identity: bool, linear: bool) -> None:
    init = model.Encoder.__init__

    def patched(self, h_dim, e1_dim, e2_dim):
        init(self, h_dim, e1_dim, e2_dim)
        if identity:
            with torch.no_grad():
                self.to_e1.weight.zero_()
                self.to_e1.bias.zero_()
                n = min(h_dim, e1_dim)
                self.to_e1.weight[:n, :n] = torch.eye(n)
        self.to_e1.requires_grad_(False)  # out of P1's optimizer

    model.Encoder.__init__ = patched
    if linear:
        model.Encoder.forward = lambda self, H: (self.to_e1(H), torch.tanh(self.to_e2(H)))


def _patch_na(transform=None, before_m=None, after=None) -> None:
    """NA's construction (``before_m`` runs before M is built, ``after`` on the built model) and M's input."""
    init, estimator = model.StiseNet.__init__, model.Estimator.__init__
    building: list = []

    def estimator_init(self, *args):
        if building and building[-1].variant == "na" and before_m:
            before_m(building[-1])
        estimator(self, *args)

    def patched(self, config, unet=None):
        building.append(config)
        try:
            init(self, config, unet)
        finally:
            building.pop()
        if config.variant == "na" and after:
            after(self)

    model.Estimator.__init__, model.StiseNet.__init__ = estimator_init, patched
    if transform:
        run = model.StiseNet._run

        def _run(self, batch, state):
            if self.E is not None:
                return run(self, batch, state)
            state = state or {}
            H, new = self._features(batch, state)
            logits, new["M"] = self.M(transform(H), state.get("M"))
            return {"H": H, "logits": logits}, new

        model.StiseNet._run = _run


def _reinit(module: torch.nn.Module, seed: int) -> None:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for m in module.modules():
            if m is not module and hasattr(m, "reset_parameters"):
                m.reset_parameters()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--probe", required=True, help="one of " + ", ".join(PROBES))
    ap.add_argument("stise", nargs=argparse.REMAINDER, help="-- then the stise command line")
    args = ap.parse_args()
    probe = args.probe
    if probe.startswith("frozen-"):
        _patch_encoder(identity="identity" in probe, linear=probe.endswith("-linear"))
    elif probe == "na-tanh":
        _patch_na(transform=torch.tanh)
    elif probe == "na-init-like-no":
        _patch_na(before_m=lambda cfg: model.Encoder(cfg.h_dim, cfg.e1_dim, cfg.e2_dim))
    elif probe.startswith("m-init:") and probe[7:].isdigit():
        _patch_na(after=lambda net: _reinit(net.M, int(probe[7:])))
    else:
        raise SystemExit(f"--probe {probe!r}: use one of {', '.join(PROBES)}")
    from stisebench.cli import main as stise

    argv = args.stise[1:] if args.stise[:1] == ["--"] else args.stise
    return stise(argv)


if __name__ == "__main__":
    sys.exit(main())
