"""StiseNet's losses (paper Eq. 4-10) with Unified Adversarial Invariance's random-target scheme.

The paper's objective is min_P1 max_P2 L with
L = alpha L_M(s, M(e1)) + beta L_R(H, R(psi(e1), e2)) + gamma (L_f(e2, f1(e1)) + L_f(e1, f2(e2))) + delta L_D(l, D(e1)),
L_M, L_D cross-entropy, L_R, L_f mean squared error. Following Jaiswal et al. (UAI), the max is
not taken by gradient ascent: each side minimises its own loss.

- P2 = {f1, f2, D} learns the true targets on detached codes:
  ``loss_p2 = gamma (loss_f1 + loss_f2) + delta loss_d``.
- P1 = {extractors, E, M, R} makes the adversaries' outputs uninformative: f1(e1) and f2(e2) are
  pulled towards random vectors drawn uniformly in [-1, 1] (the range of the tanh codes), fresh
  each call, and D(e1) towards the uniform distribution over techniques:
  ``loss_p1 = alpha loss_m + beta loss_r + gamma (adv_f1 + adv_f2) + delta adv_d``.

The reconstruction target H is detached: H is itself learned, and letting L_R pull on its target
would reward extractors that make H trivial to rebuild instead of informative.

:func:`monitor_terms` adds what the losses alone do not show, logged beside them: D's accuracy on
e1 (against chance, ``100 / n_techniques``) and the reference levels of ``loss_f1``/``loss_f2``,
the error of an uninformative disentangler (one predicting the batch mean of its target code).

Padded batches (:func:`stisenet.windows.pad_windows`, windows of different lengths) carry
``batch["valid"]`` (B, T) bool: every term is then a mean over the real frames only (padding
frames are unlabelled, so L_M skips them anyway). Without it every frame counts.
"""

import torch
import torch.nn.functional as F

from stisenet.config import StiseNetConfig
from stisenet.variants import ADVERSARIAL


def masked_cross_entropy(logits: torch.Tensor, target: torch.Tensor,
                         weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean cross-entropy over the frames whose target is not -1 (0 when there are none).

    Parameters
    ----------
    logits : torch.Tensor
        (B, T, C) class logits.
    target : torch.Tensor
        (B, T) integer class ids, -1 where unlabeled.
    weight : torch.Tensor, optional
        (C,) per-class weights (:func:`class_weights`): the mean is then weighted, each frame's
        term times its class's weight, divided by the sum of those weights.
    """
    flat_logits, flat_target = logits.flatten(0, 1), target.flatten().long()  # (B*T, C), (B*T,)
    total = F.cross_entropy(flat_logits, flat_target, weight=weight, ignore_index=-1, reduction="sum")
    labelled = flat_target != -1
    if weight is None:
        return total / labelled.sum().clamp(min=1)
    return total / weight[flat_target[labelled]].sum().clamp(min=1e-12)


def class_weights(counts: torch.Tensor, power: float) -> torch.Tensor:
    """Per-class loss weights from training frame counts: ``(N / (C n_c)) ** power``.

    ``N`` is the number of labelled frames, ``C`` the number of classes that occur (``n_c > 0``);
    a class that never occurs gets weight 1 (it is never a target). ``power`` 0 gives all ones,
    1 inverse frequency (every class then weighs as much in total), values between soften it.

    Parameters
    ----------
    counts : torch.Tensor
        (C,) labelled frames per class.
    power : float
        Exponent in [0, 1].

    Examples
    --------
    >>> class_weights(torch.tensor([30, 10, 0]), 1.0)
    tensor([0.6667, 2.0000, 1.0000])
    >>> class_weights(torch.tensor([30, 10, 0]), 0.0)
    tensor([1., 1., 1.])
    """
    counts = counts.double()
    seen = counts > 0
    weights = torch.ones_like(counts)
    weights[seen] = (counts.sum() / (seen.sum() * counts[seen])) ** power
    return weights.float()


def uniform_cross_entropy(logits: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Mean cross-entropy between softmax(logits) over the last axis and the uniform distribution.

    ``valid`` (B, T) bool, optional: average over those frames of (B, T, C) logits only.
    """
    if valid is None:
        return -logits.log_softmax(dim=-1).mean()
    return -(logits.log_softmax(dim=-1).mean(dim=-1) * valid).sum() / valid.sum().clamp(min=1)


def frame_mse(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Mean squared error of (B, T, D) tensors; with ``valid`` (B, T) bool, over those frames only."""
    if valid is None:
        return F.mse_loss(pred, target)
    return ((pred - target) ** 2 * valid.unsqueeze(-1)).sum() / (valid.sum() * pred.shape[-1]).clamp(min=1)


class _ReverseGradient(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad):
        return -grad


def reverse_gradient(x: torch.Tensor) -> torch.Tensor:
    """Identity forward; the negated gradient backward (Ganin & Lempitsky's gradient-reversal layer).

    Examples
    --------
    >>> x = torch.ones(2, requires_grad=True)
    >>> reverse_gradient(x).sum().backward()
    >>> x.grad
    tensor([-1., -1.])
    """
    return _ReverseGradient.apply(x)


def random_code(like: torch.Tensor) -> torch.Tensor:
    """A random target for a tanh code: uniform in [-1, 1], same shape as ``like``."""
    return torch.rand_like(like) * 2 - 1


def stisenet_losses(
    out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], config: StiseNetConfig,
    class_weight: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Every loss term of one batch, and the two sides' objectives.

    Parameters
    ----------
    out : dict of str to torch.Tensor
        ``StiseNet.forward`` output.
    batch : dict of str to torch.Tensor
        Needs ``"state"`` (B, T) int, -1 where unlabeled, and for variant "stisenet"
        ``"technique"`` (B,) int technique cluster l, -1 where unknown; optionally ``"valid"``
        (B, T) bool, the real frames of a padded batch.
    config : StiseNetConfig
        Loss weights and variant.
    class_weight : torch.Tensor, optional
        (n_classes,) weights of L_M's frames by state (:func:`class_weights`); None: unweighted.

    Returns
    -------
    dict of str to torch.Tensor
        Scalars ``loss_m`` and ``loss_p1``; unless variant "na" also ``loss_r``, ``loss_f1``,
        ``loss_f2``, ``adv_f1``, ``adv_f2``, ``loss_task``, ``loss_p2``; for "stisenet" also
        ``loss_d``, ``adv_d``. ``loss_p1`` is P1's objective, ``loss_p2`` P2's, ``loss_task``
        P1's without the adversarial terms (``alpha loss_m + beta loss_r``: the warm-up's objective,
        and P1's own part of a gradient-reversal update).
    """
    terms = {"loss_m": masked_cross_entropy(out["logits"], batch["state"], class_weight)}
    if config.variant not in ADVERSARIAL:  # "na" and the baselines: L_M only
        terms["loss_p1"] = config.alpha * terms["loss_m"]
        return terms
    e1, e2, valid = out["e1"], out["e2"], batch.get("valid")
    terms["loss_r"] = frame_mse(out["recon"], out["H"].detach(), valid)
    terms["loss_f1"] = frame_mse(out["f1"], e2.detach(), valid)
    terms["loss_f2"] = frame_mse(out["f2"], e1.detach(), valid)
    terms["adv_f1"] = frame_mse(out["f1"], random_code(e2), valid)
    terms["adv_f2"] = frame_mse(out["f2"], random_code(e1), valid)
    terms["loss_task"] = config.alpha * terms["loss_m"] + config.beta * terms["loss_r"]  # P1's non-adversarial part
    loss_p1 = terms["loss_task"] + config.gamma * (terms["adv_f1"] + terms["adv_f2"])
    loss_p2 = config.gamma * (terms["loss_f1"] + terms["loss_f2"])
    if config.variant == "stisenet":
        if "technique" not in batch:
            raise ValueError("variant 'stisenet' needs batch['technique'], (B,) technique cluster ids (-1 unknown); "
                             "add it or use variant 'no'")
        d_logits = out["d_logits"]  # (B, T, n_techniques)
        technique = batch["technique"].long().view(-1, 1).expand(d_logits.shape[:2])  # (B,) -> (B, T)
        if valid is not None:
            technique = technique.masked_fill(~valid, -1)  # no label on padding
        terms["loss_d"] = masked_cross_entropy(d_logits, technique)
        terms["adv_d"] = uniform_cross_entropy(d_logits, valid)
        loss_p1 = loss_p1 + config.delta * terms["adv_d"]
        loss_p2 = loss_p2 + config.delta * terms["loss_d"]
    terms["loss_p1"], terms["loss_p2"] = loss_p1, loss_p2
    return terms


@torch.no_grad()
def monitor_terms(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """How far the adversaries get, per batch: D's accuracy and the disentanglers' reference errors.

    Parameters
    ----------
    out : dict of str to torch.Tensor
        ``StiseNet.forward`` output (with P2's outputs).
    batch : dict of str to torch.Tensor
        ``"technique"`` (B,) int, -1 where unknown, when ``out`` has ``d_logits``.

    Returns
    -------
    dict of str to torch.Tensor
        Scalars, none for a model without codes. With e1/e2: ``ref_f1``, the mean squared error
        of predicting e2 by its mean over the batch's frames (e2's variance, averaged over its
        dimensions: the ``loss_f1`` of an f1 that learned nothing from e1), and ``ref_f2``, the
        same for e1. With D: ``acc_d``, the % of the labelled frames whose technique D(e1)
        picks (NaN when the batch has no technique label).
    """
    terms = {}
    if "e1" not in out:
        return terms
    for name, code in (("ref_f1", out["e2"]), ("ref_f2", out["e1"])):
        flat = code.detach().flatten(0, -2)  # (B*T, D)
        terms[name] = (flat - flat.mean(0)).square().mean()
    if "d_logits" in out and "technique" in batch:
        d_logits = out["d_logits"].detach()  # (B, T, n_techniques)
        technique = batch["technique"].long().view(-1, 1).expand(d_logits.shape[:2])  # (B, T)
        labelled = technique != -1
        hits = (d_logits.argmax(-1) == technique) & labelled
        terms["acc_d"] = 100.0 * hits.sum() / labelled.sum()  # NaN (0 / 0) without labels
    return terms
