"""StiseNet model, losses and scheduled adversarial optimizer, on tiny synthetic tensors."""

import itertools
import json
import math

import numpy as np
import pytest
import torch

from stisenet.config import MODALITIES, RECIPES, StiseNetConfig
from stisenet.losses import masked_cross_entropy, stisenet_losses
from stisenet.model import StiseNet
from stisenet.schedule import ScheduledAdversarialOptimizer
from stisenet.unet import UNet, mask_to_channel, to_paper_classes

torch.set_num_threads(1)

B, T, K, E, S = 2, 8, 6, 2, 32
TERMS = {
    "stisenet": {"loss_m", "loss_r", "loss_f1", "loss_f2", "adv_f1", "adv_f2", "loss_d", "adv_d", "loss_task",
                 "loss_p1", "loss_p2"},
    "no": {"loss_m", "loss_r", "loss_f1", "loss_f2", "adv_f1", "adv_f2", "loss_task", "loss_p1", "loss_p2"},
    "na": {"loss_m", "loss_p1"},
}
MONITORS = {"stisenet": {"acc_d", "ref_f1", "ref_f2"}, "no": {"ref_f1", "ref_f2"}, "na": set()}  # monitor_terms


def recipe_fields(name: str) -> dict:
    return dict(RECIPES[name])


def tiny(fields: dict | None = None, **overrides) -> StiseNetConfig:
    """A tiny model, with the paper's adversarial recipe unless ``fields`` or ``overrides`` say otherwise."""
    sizes = RECIPES["paper"] | dict(image_size=S, vis_width=4, vis_depth=2, t_obs=4, kin_dim=K, evt_dim=E, n_vis=6, n_kin=6, n_evt=4,
                 e1_dim=8, e2_dim=8, m_hidden=8, d_hidden=8, n_classes=3, n_techniques=2)
    return StiseNetConfig(**(sizes | (fields or {}) | overrides))


def make_batch(seed: int = 0, vis_channels: int = 4) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    state = torch.randint(0, 3, (B, T), generator=g)
    state[:, 0] = -1  # an unlabeled frame
    return {
        "vis": torch.rand(B, T, vis_channels, S, S, generator=g),
        "kin": torch.randn(B, T, K, generator=g),
        "evt": torch.randint(0, 2, (B, T, E), generator=g).float(),
        "state": state,
        "technique": torch.tensor([0, 1]),
    }


def perturbed_after(batch: dict, modality: str, t: int) -> dict:
    changed = dict(batch)
    x = batch[modality].clone()
    x[:, t + 1:] = torch.rand_like(x[:, t + 1:]) * 3 - 1
    changed[modality] = x
    return changed


def logits(model: StiseNet, batch: dict) -> torch.Tensor:
    with torch.no_grad():
        return model(batch)["logits"]


def param_ids(params) -> set[int]:
    return {id(p) for p in params}


# (1) causality ---------------------------------------------------------------------------------

@pytest.mark.parametrize("modality", MODALITIES)
@pytest.mark.parametrize("causal", [True, False])
def test_logits_at_t_see_the_future_only_when_non_causal(modality, causal):
    torch.manual_seed(0)
    model = StiseNet(tiny(causal=causal))
    batch, t = make_batch(), 4
    changed = perturbed_after(batch, modality, t)
    for train_mode in (True, False):  # GroupNorm, no batch statistics: causal in both modes
        model.train(train_mode)
        before, after = logits(model, batch), logits(model, changed)
        assert not torch.allclose(before[:, t + 1:], after[:, t + 1:], atol=1e-6, rtol=0)
        same_past = torch.allclose(before[:, :t + 1], after[:, :t + 1], atol=1e-6, rtol=0)
        assert same_past == causal


def test_causal_with_attached_unet():
    torch.manual_seed(0)
    model = StiseNet(tiny(), UNet(width=4, depth=2)).eval()
    batch, t = make_batch(vis_channels=3), 3
    before, after = logits(model, batch), logits(model, perturbed_after(batch, "vis", t))
    assert torch.allclose(before[:, :t + 1], after[:, :t + 1], atol=1e-6, rtol=0)


# (2) schedule ----------------------------------------------------------------------------------

def test_schedule_updates_one_side_per_batch():
    torch.manual_seed(0)
    model = StiseNet(tiny(recipe_fields("paper")))
    opt = ScheduledAdversarialOptimizer(model)
    names = {id(p): n for n, p in model.named_parameters()}
    p1 = {names[id(p)] for p in model.p1_parameters()}
    p2 = {names[id(p)] for p in model.p2_parameters()}
    assert p1.isdisjoint(p2) and p1 | p2 == set(names.values())
    batch, phases = make_batch(), []
    for i in range(12):
        before = {n: p.detach().clone() for n, p in model.named_parameters()}
        report = opt.step(batch)
        moved = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
        phases.append(report["phase"])
        assert report["step"] == i
        assert moved and moved <= (p1 if report["phase"] == "p1" else p2)
        assert set(report) == {"phase", "step"} | TERMS["stisenet"] | MONITORS["stisenet"]
        assert all(math.isfinite(report[k]) for k in TERMS["stisenet"])
    assert phases == (["p1"] + ["p2"] * 5) * 2
    assert phases.count("p1") == 2 and phases.count("p2") == 10

    resumed = ScheduledAdversarialOptimizer(model)
    resumed.load_state_dict(opt.state_dict())
    assert resumed.n_steps == 12 and resumed.next_phase() == "p1"
    assert resumed.opt_p2.state_dict()["state"] and resumed.opt_p1.state_dict()["state"]


def test_schedule_ratio_is_configurable():
    opt = ScheduledAdversarialOptimizer(StiseNet(tiny(p1_steps=2, p2_steps=3, modalities="kin")))
    phases = []
    for opt.n_steps in range(10):
        phases.append(opt.next_phase())
    assert phases == ["p1", "p1", "p2", "p2", "p2"] * 2


def test_warm_up_trains_p1_on_its_task_alone_then_the_schedule_starts():
    import copy

    torch.manual_seed(0)
    model = StiseNet(tiny(recipe_fields("paper"), warmup_steps=3, p2_steps=2))
    twin = copy.deepcopy(model)  # the same update by hand: Adam on P1, loss_task = L_M + L_R
    opt = ScheduledAdversarialOptimizer(model)
    twin_opt = torch.optim.Adam(twin.p1_parameters(), lr=twin.config.lr)
    batch, phases = make_batch(), []
    for i in range(3):
        before = [p.detach().clone() for p in model.p2_parameters()]
        torch.manual_seed(i)  # the same dropout draws for both
        phases.append(opt.step(batch)["phase"])
        assert all(torch.equal(p, b) for p, b in zip(model.p2_parameters(), before))  # P2 waits
        torch.manual_seed(i)
        twin.train()
        twin.zero_grad(set_to_none=True)
        terms = stisenet_losses(twin(batch), batch, twin.config)
        assert terms["loss_task"].item() == pytest.approx(terms["loss_m"].item() + terms["loss_r"].item())
        terms["loss_task"].backward(inputs=list(twin.p1_parameters()))
        torch.nn.utils.clip_grad_norm_(list(twin.p1_parameters()), twin.config.grad_clip)
        twin_opt.step()
    for p, q in zip(model.parameters(), twin.parameters()):
        assert torch.allclose(p, q, atol=1e-6)
    phases += [opt.step(batch)["phase"] for _ in range(6)]
    assert phases == ["warmup"] * 3 + ["p1", "p2", "p2"] * 2


def test_gradient_reversal_trains_both_sides_at_once_and_p1_against_the_adversaries():
    torch.manual_seed(0)
    model = StiseNet(tiny(recipe_fields("paper"), adversary="reversal"))
    opt = ScheduledAdversarialOptimizer(model)
    batch = make_batch()
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    report = opt.step(batch)
    assert report["phase"] == "joint" and set(report) == {"phase", "step"} | TERMS["stisenet"] | MONITORS["stisenet"]
    moved = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
    names = {id(p): n for n, p in model.named_parameters()}
    assert {names[id(p)] for p in model.p2_parameters()} <= moved
    assert any(names[id(p)].startswith("E.") for p in model.p1_parameters()) and any(n.startswith("E.") for n in moved)
    # through the reversal layer, the encoder's gradient from D's loss is minus the plain one
    from stisenet.losses import reverse_gradient

    out = model(batch)
    for reverse, sign in ((False, 1.0), (True, -1.0)):
        e1 = out["e1"]
        d = model.D(reverse_gradient(e1) if reverse else e1)
        technique = batch["technique"].long().view(-1, 1).expand(d.shape[:2])
        loss = torch.nn.functional.cross_entropy(d.flatten(0, 1), technique.flatten())
        (grad,) = torch.autograd.grad(loss, e1, retain_graph=True)
        if not reverse:
            plain = grad
        else:
            assert torch.allclose(grad, -plain)


def test_recipes_expand_under_given_fields_and_the_papers_stays_named():
    paper = StiseNetConfig.from_dict({"recipe": "paper", "delta": 0.1})
    assert (paper.p1_steps, paper.p2_steps, paper.warmup_steps, paper.adversary, paper.gamma, paper.delta) == (
        1, 5, 0, "alternate", 1.0, 0.1)
    assert StiseNetConfig.from_dict({"recipe": "default"}) == StiseNetConfig()
    with pytest.raises(ValueError, match=r"StiseNetConfig.recipe is 'fast'; use one of"):
        StiseNetConfig.from_dict({"recipe": "fast"})
    for bad, field in (({"warmup_steps": -1}, "warmup_steps"), ({"adversary": "minimax"}, "adversary")):
        with pytest.raises(ValueError, match=f"StiseNetConfig.{field}"):
            StiseNetConfig(**bad)


# (3) gradients and the frozen UNet --------------------------------------------------------------

def test_gradients_reach_every_p1_module_and_never_the_frozen_unet():
    torch.manual_seed(0)
    unet = UNet(width=4, depth=2)
    model = StiseNet(tiny(), unet)
    trunk = model.extractors["vis"].trunk
    mask_filters = trunk.blocks[0][0].weight[:, 3].clone()
    model.extractors["vis"].init_from_unet(unet)
    for (name, w_unet), w_trunk in zip(unet.encoder.state_dict().items(), trunk.state_dict().values()):
        assert torch.equal(w_trunk[:, :3], w_unet) if name == "blocks.0.0.weight" else torch.equal(w_trunk, w_unet)
    assert torch.equal(trunk.blocks[0][0].weight[:, 3], mask_filters)  # mask channel keeps its own init

    unet_ids = param_ids(unet.parameters())
    assert unet_ids.isdisjoint(param_ids(model.p1_parameters()) | param_ids(model.p2_parameters()))
    unet_state = {k: v.clone() for k, v in unet.state_dict().items()}
    opt = ScheduledAdversarialOptimizer(model)
    batch = make_batch(vis_channels=3)

    assert opt.step(batch)["phase"] == "p1"
    assert set(model.p1_modules()) == {"extractors.vis", "extractors.kin", "extractors.evt", "E", "M", "R"}
    for module_name, module in model.p1_modules().items():
        for name, p in module.named_parameters():
            assert p.grad is not None and p.grad.abs().sum() > 0, f"no gradient in {module_name}.{name}"
    assert all(p.grad is None for p in model.p2_parameters())

    assert opt.step(make_batch(1, vis_channels=4))["phase"] == "p2"  # channel 3 replaced by the UNet's mask
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.p2_parameters())
    assert all(p.grad is None for p in model.p1_parameters())

    for _ in range(4):
        opt.step(batch)
    model.train()
    assert not unet.training and not any(p.requires_grad for p in unet.parameters())
    assert all(p.grad is None for p in unet.parameters())
    assert all(torch.equal(v, unet_state[k]) for k, v in unet.state_dict().items())


# (4) variants and modalities ---------------------------------------------------------------------

@pytest.mark.parametrize("variant, p2_modules, out_keys", [
    ("stisenet", {"f1", "f2", "D"}, {"H", "e1", "e2", "logits", "recon", "f1", "f2", "d_logits"}),
    ("no", {"f1", "f2"}, {"H", "e1", "e2", "logits", "recon", "f1", "f2"}),
    ("na", set(), {"H", "logits"}),
])
def test_variants_build_and_train(variant, p2_modules, out_keys):
    torch.manual_seed(0)
    cfg = tiny(variant=variant)
    model = StiseNet(cfg)
    assert set(model.p2_modules()) == p2_modules
    assert (model.D is None) == (variant != "stisenet")
    assert (model.E is None) == (model.R is None) == (model.f1 is None) == (variant == "na")
    assert model.M.lstm.input_size == (cfg.h_dim if variant == "na" else cfg.e1_dim)
    batch = make_batch()
    if variant != "stisenet":
        del batch["technique"]  # only D needs it
    out = model(batch)
    assert set(out) == out_keys and out["logits"].shape == (B, T, cfg.n_classes)
    opt = ScheduledAdversarialOptimizer(model)
    reports = [opt.step(batch) for _ in range(6)]
    assert [r["phase"] for r in reports] == (["p1"] * 6 if variant == "na" else ["p1"] + ["p2"] * 5)
    assert all(set(r) == {"phase", "step"} | TERMS[variant] | MONITORS[variant] for r in reports)
    assert all(math.isfinite(r[k]) for r in reports for k in TERMS[variant])


@pytest.mark.parametrize("causal", [True, False])
def test_every_modality_subset(causal):
    batch = make_batch()
    for n in range(1, 4):
        for modalities in itertools.combinations(MODALITIES, n):
            cfg = tiny(modalities=modalities, causal=causal)
            out = StiseNet(cfg)({m: batch[m] for m in modalities})
            assert out["H"].shape == (B, T, cfg.h_dim) and out["logits"].shape == (B, T, cfg.n_classes)


# (5) validation ----------------------------------------------------------------------------------

def test_defaults_are_the_papers():
    cfg = StiseNetConfig()
    assert (cfg.fps, cfg.t_obs, cfg.image_size, cfg.in_channels) == (10, 20, 256, 4)
    assert (cfg.n_vis, cfg.n_kin, cfg.n_evt, cfg.psi) == (40, 40, 4, 0.4)
    paper = StiseNetConfig(**RECIPES["paper"])  # the schedule the paper gives (the defaults are our search's)
    assert (paper.p1_steps, paper.p2_steps, paper.warmup_steps, paper.adversary) == (1, 5, 0, "alternate")
    assert cfg.variant == "stisenet" and cfg.causal and cfg.modalities == MODALITIES


@pytest.mark.parametrize("overrides, field", [
    ({"variant": "adversarial"}, "variant"),
    ({"modalities": ("vis", "depth")}, "modalities"),
    ({"modalities": ()}, "modalities"),
    ({"psi": 1.0}, "psi"),
    ({"n_kin": 0}, "n_kin"),
    ({"t_obs": 2.5}, "t_obs"),
    ({"causal": "yes"}, "causal"),
    ({"in_channels": 5}, "in_channels"),
    ({"image_size": 250}, "image_size"),
    ({"n_techniques": 1}, "n_techniques"),
    ({"gamma": -1.0}, "gamma"),
    ({"lr": "fast"}, "lr"),
    ({"psi": None}, "psi"),
])
def test_config_errors_name_the_field(overrides, field):
    with pytest.raises(ValueError, match=rf"^StiseNetConfig\.{field} .*; ") as err:
        StiseNetConfig(**overrides)
    assert "\n" not in str(err.value)


def test_config_round_trips_through_json():
    cfg = tiny(modalities="kin, vis", causal=False, variant="no")
    assert cfg.modalities == ("vis", "kin")  # canonical order
    assert StiseNetConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="unknown key.*'n_layer'"):
        StiseNetConfig.from_dict(cfg.to_dict() | {"n_layer": 3})


def test_bad_inputs_are_clear_errors():
    model = StiseNet(tiny())
    batch = make_batch()
    with pytest.raises(ValueError, match=r"batch lacks \['evt'\]"):
        model({"vis": batch["vis"], "kin": batch["kin"]})
    with pytest.raises(ValueError, match=r"batch\['kin'\] has shape \(2, 8, 5\), expected \(B, T, 6\)"):
        model(batch | {"kin": batch["kin"][..., :5]})
    with pytest.raises(ValueError, match="technique"):
        ScheduledAdversarialOptimizer(model).step({k: v for k, v in batch.items() if k != "technique"})
    with pytest.raises(ValueError, match="in_channels=4"):
        StiseNet(tiny(in_channels=3), UNet(width=4, depth=2))


def test_unlabeled_frames_are_ignored():
    logits, state = torch.randn(B, T, 3), torch.randint(0, 3, (B, T))
    state[0, :5] = -1
    keep = state != -1
    expected = torch.nn.functional.cross_entropy(logits[keep], state[keep])
    assert torch.allclose(masked_cross_entropy(logits, state), expected)
    assert masked_cross_entropy(logits, torch.full((B, T), -1)) == 0


# UNet and masks ----------------------------------------------------------------------------------

def test_mask_helpers_map_sim_ids_to_paper_classes():
    ids = np.arange(6, dtype=np.uint8).reshape(2, 3)
    expected = np.array([[0, 1, 2], [2, 2, 2]], dtype=np.uint8)
    np.testing.assert_array_equal(to_paper_classes(ids), expected)
    assert torch.equal(to_paper_classes(torch.from_numpy(ids)), torch.from_numpy(expected))
    np.testing.assert_array_equal(mask_to_channel(expected), expected.astype(np.float32) / 2)
    assert mask_to_channel(expected).dtype == np.float32
    with pytest.raises(ValueError, match="mask ids"):
        to_paper_classes(np.array([6]))


def test_unet_segments_and_freezes():
    unet = UNet(width=4, depth=3)
    assert unet(torch.rand(2, 3, S, S)).shape == (2, 3, S, S)
    assert unet.predict(torch.rand(2, 3, S, S)).shape == (2, S, S)
    unet.freeze().train()
    assert not unet.training and not any(p.requires_grad for p in unet.parameters())


def test_a_frozen_unet_predicts_a_batch_once_per_weights():
    """Inside keeping_masks, kept masks are the ids a fresh forward pass gives; another batch or
    changed weights are predicted afresh; a U-Net still training, or a call outside the block,
    keeps nothing."""
    from stisenet import unet as unet_module

    torch.manual_seed(0)
    net, x = UNet(width=4, depth=3), torch.rand(5, 3, S, S)
    unet_module.clear_masks()
    with unet_module.keeping_masks():
        net.predict(x)
        assert len(unet_module._MASKS) == 0
        net.freeze()
        first = net.predict(x)
        assert len(unet_module._MASKS) == 1 and first.dtype == torch.int64
        assert torch.equal(first, net(x).argmax(dim=1))
        assert torch.equal(net.predict(x.clone()), first) and len(unet_module._MASKS) == 1
        net.predict(x[:4])
        assert len(unet_module._MASKS) == 2
        with torch.no_grad():
            net.head.bias += torch.tensor([0.0, 0.0, 100.0])  # every pixel now class 2
        assert (net.predict(x) == 2).all() and len(unet_module._MASKS) == 3
    net.predict(torch.rand(2, 3, S, S))
    assert len(unet_module._MASKS) == 3
    unet_module.clear_masks()


# (6) sanity: a tiny model overfits a tiny batch ---------------------------------------------------

def test_tiny_model_overfits_a_tiny_batch():
    torch.manual_seed(0)
    model = StiseNet(tiny(modalities=("kin", "evt"), p2_steps=1, lr=1e-2))
    opt = ScheduledAdversarialOptimizer(model)
    batch = make_batch()
    batch["state"] = batch["kin"][..., :3].argmax(-1)  # the state is readable from the kinematics
    reports = [opt.step(batch) for _ in range(200)]
    loss_m = [r["loss_m"] for r in reports if r["phase"] == "p1"]
    assert loss_m[-1] < 0.25 * loss_m[0], loss_m
