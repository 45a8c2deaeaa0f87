"""The scheduled adversarial optimizer (paper Sec. II-E), with a warm-up and a gradient-reversal variant.

Each update has a phase (:func:`stisenet.variants.phase_at`, which also counts training budgets
in P1 updates):

- ``"warmup"`` (the first ``warmup_steps`` updates): P1 alone on ``loss_task`` (L_M and L_R, no
  adversarial term); P2 does not move.
- ``adversary="alternate"``, the paper's: cycles of ``p1_steps`` ``"p1"`` updates, then
  ``p2_steps`` ``"p2"`` updates (paper: 1:5). A P1 update back-propagates ``loss_p1`` into P1's
  parameters only (P2's weights act as constants); a P2 update runs P1 without a graph and trains
  f1, f2, D on the detached codes.
- ``adversary="reversal"``: every update is ``"joint"``. f1, f2 and D read e1 and e2 through a
  gradient-reversal layer; one backward pass of ``loss_task + loss_p2`` trains P2 to minimise its
  losses and P1 to minimise its task while maximising the adversaries' losses.

With variant "na" (and the kinematics-only baselines) there is no P2 and every batch is a P1
update. A frozen UNet belongs to neither group.
"""

import torch

from stisenet.losses import monitor_terms, reverse_gradient, stisenet_losses
from stisenet.model import StiseNet
from stisenet.variants import ADVERSARIAL, phase_at


class ScheduledAdversarialOptimizer:
    """Two Adam optimizers over StiseNet's disjoint parameter groups P1 and P2, scheduled per batch.

    Parameters
    ----------
    model : StiseNet
        The model; its config gives the schedule, learning rate, gradient clipping and loss weights.
    class_weight : torch.Tensor, optional
        (n_classes,) weights of the state loss L_M by class (:func:`stisenet.losses.class_weights`),
        on the model's device; None: unweighted.
    """

    def __init__(self, model: StiseNet, class_weight: torch.Tensor | None = None):
        self.model = model
        self.class_weight = class_weight
        self.config = model.config
        self.p1_params = [p for p in model.p1_parameters() if p.requires_grad]  # frozen modules stay out
        self.p2_params = [p for p in model.p2_parameters() if p.requires_grad]
        self.opt_p1 = torch.optim.Adam(self.p1_params, lr=self.config.lr)
        self.opt_p2 = torch.optim.Adam(self.p2_params, lr=self.config.lr) if self.p2_params else None
        if (self.opt_p2 is not None) != (self.config.variant in ADVERSARIAL):
            raise ValueError(f"variant {self.config.variant!r} model with {len(self.p2_params)} trainable P2 "
                             "parameters; an adversarial variant needs them, the others have none")
        self.n_steps = 0

    def next_phase(self) -> str:
        """The phase of the next ``step`` (:func:`phase_at`): ``"p1"``, ``"p2"``, ``"warmup"`` or ``"joint"``."""
        return phase_at(self.n_steps, self.config)

    def step(self, batch: dict[str, torch.Tensor]) -> dict[str, float | str | int]:
        """Update one side on one batch (the model is put in training mode).

        Parameters
        ----------
        batch : dict of str to torch.Tensor
            Model inputs plus ``"state"`` and, for variant "stisenet", ``"technique"``
            (see ``stisenet_losses``), on the model's device.

        Returns
        -------
        dict
            ``"phase"`` (see :meth:`next_phase`), ``"step"`` (index of this update), every loss
            term of ``stisenet_losses`` and every entry of ``monitor_terms`` as a float, whichever
            side ran (``acc_d`` is NaN on a batch without technique labels).
        """
        phase = self.next_phase()
        self.model.train()
        self.model.zero_grad(set_to_none=True)
        if phase in ("p1", "warmup"):
            out = self.model(batch)
            terms = stisenet_losses(out, batch, self.config, self.class_weight)
            loss = terms["loss_p1"] if phase == "p1" else terms["loss_task"]  # warm-up: adversarial variants only
            loss.backward(inputs=self.p1_params)
            params, optimizers = self.p1_params, [self.opt_p1]
        elif phase == "joint":
            out = self.model(batch)
            out |= self.model.adversaries(reverse_gradient(out["e1"]), reverse_gradient(out["e2"]))
            terms = stisenet_losses(out, batch, self.config, self.class_weight)
            (terms["loss_task"] + terms["loss_p2"]).backward(inputs=self.p1_params + self.p2_params)
            params, optimizers = self.p1_params + self.p2_params, [self.opt_p1, self.opt_p2]
        else:
            with torch.no_grad():
                out = self.model(batch)
            out |= self.model.adversaries(out["e1"], out["e2"])  # P2 outputs with a graph over P2 only
            terms = stisenet_losses(out, batch, self.config, self.class_weight)
            terms["loss_p2"].backward()
            params, optimizers = self.p2_params, [self.opt_p2]
        if self.config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, self.config.grad_clip)
        for optimizer in optimizers:
            optimizer.step()
        terms |= monitor_terms(out, batch)  # measured before this update, like the losses
        values = torch.stack([t.detach() for t in terms.values()]).tolist()  # one device sync
        report = {"phase": phase, "step": self.n_steps, **dict(zip(terms, values))}
        self.n_steps += 1
        return report

    def state_dict(self) -> dict:
        """Step count and both optimizers' states, for checkpoints."""
        return {"n_steps": self.n_steps, "p1": self.opt_p1.state_dict(),
                "p2": self.opt_p2.state_dict() if self.opt_p2 is not None else None}

    def load_state_dict(self, state: dict) -> None:
        """Restore ``state_dict`` output (the schedule resumes where it stopped)."""
        self.n_steps = state["n_steps"]
        self.opt_p1.load_state_dict(state["p1"])
        if self.opt_p2 is not None:
            self.opt_p2.load_state_dict(state["p2"])
