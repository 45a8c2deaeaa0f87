"""StiseNet (Qin et al., "Learning Invariant Representation of Tasks for Robust Surgical State Estimation").

Per frame t, each modality has its own feature extractor (Sec. II-A):

- vis: CNN-LSTM. A U-Net-encoder-style conv trunk reads the RGB + mask image, its deepest map is
  average-pooled to a ``vis_grid`` x ``vis_grid`` grid of cells (1: the spatial mean), an LSTM turns
  the sequence into h_vis (n_vis). The grid keeps where the instruments and the needle are, which a
  spatial mean discards (docs/format.md, "StiseNet defaults").
- kin: an LSTM encoder with input attention (Eq. 1-2, after DA-RNN): a softmax weight per
  kinematic column, computed from the previous LSTM state (h, c) and each column's last t_obs
  values, scales x_t before the LSTM step. h_kin has n_kin values. Inputs are expected
  normalised (e.g. z-scored per column by the data loader).
- evt: the same encoder over the event columns (n_evt).

H = [h_vis, h_kin, h_evt] (configured modalities only). The encoder E maps H to
e1 = tanh(FC(H)) and e2 = tanh(FC(H)); the estimator M (an LSTM decoder) reads e1 and gives
per-frame state logits; the reconstructor R (one FC layer) rebuilds H from [psi(e1), e2], psi a
dropout on that path only; the disentanglers f1: e1 -> e2 and f2: e2 -> e1 are single dense
layers (tanh, as their targets are tanh outputs); the discriminator D predicts the technique l
from e1 per frame. P1 = {extractors, E, M, R}, P2 = {f1, f2, D}.

Variants: "stisenet" (all of it), "no" (no D), "na" (no E, R, P2: M reads H).

Causality: with ``causal=True`` every recurrence runs forward only, the attention window holds
frames <= t (the first frame repeated before the start), and the conv trunk, E, R, f1, f2, D are
per-frame (GroupNorm, no batch statistics), so the logits at t depend on inputs <= t only, in
training and in eval mode. With ``causal=False`` every recurrence is bidirectional: the backward
direction is the same kind of module run on the time-reversed sequence, and its output is
concatenated to the forward one (PyTorch's convention: n_* is the width per direction).

Streaming (causal models only): ``model.stream(batch, state)`` runs a chunk of frames on from a
state and returns the state after them; ``model.step(frame, state)`` is the same for one frame,
inputs without the T axis: one frame in, one output out. ``state=None`` (or
``model.init_state(B)``) is the start of a sequence. The state holds every recurrence's (h, c)
and, per attention encoder, its history: the last t_obs - 1 input frames (empty before the first
frame, which then fills it, as the full forward repeats it before the start). ``forward(batch)``
is ``stream(batch, None)`` without the state, so stepping a sequence frame by frame gives its
full forward's outputs (up to float rounding), whatever its length.

Decisions where the paper is silent or loose:

- Eq. 4 writes L_f(e1, f1(e2)) but Table I and the text define f1 as inferring e2 from e1; we
  follow the text: f1(e1) ~ e2, f2(e2) ~ e1.
- The visual trunk is initialised from a trained UNet's encoder (``init_from_unet``). The paper
  initialises "the first three channels of the top layer" from the segmentation model: we copy
  every encoder weight, and for the first conv copy the RGB filters into input channels 0-2 and
  keep the mask channel's fresh default initialisation. The trunk is then trained with P1.
- An attached UNet (``StiseNet(config, unet)``) is frozen and produces the mask channel from RGB,
  as in the paper's pipeline. Without one the caller supplies the mask (e.g. the simulator's, via
  ``unet.to_paper_classes`` and ``unet.mask_to_channel``).
- Eq. 2's weighted input alpha_t * x_t is multiplied by K (see ``InputAttentionLSTM``).
- The attention projection width equals the LSTM width of its encoder; D is a one-hidden-layer
  MLP (d_hidden), per frame, since l is a trial-level label broadcast to every frame.
"""

import torch
from torch import nn

from stisenet.config import StiseNetConfig, require_causal
from stisenet.unet import PAPER_CLASSES, UNet, UNetEncoder, mask_to_channel


class InputAttentionLSTM(nn.Module):
    """One-direction LSTM encoder with input attention over features (paper Eq. 1-2).

    alpha_t = softmax_k( u^T tanh( W [h_{t-1}; c_{t-1}] + V X_t^k ) ), h_t = LSTM(h_{t-1}, K alpha_t * x_t),
    where X_t^k is feature k over frames t - window + 1 .. t. The factor K (ours) makes uniform
    attention the identity: the weights still sum to one, but the LSTM sees its input at the data's
    scale instead of K times smaller (a constant rescaling of the LSTM's input weights, which
    trains markedly faster from the default initialisation).

    Parameters
    ----------
    n_features : int
        Input columns K.
    hidden : int
        LSTM width (also the attention projection width).
    window : int
        Frames of history each attention score sees (t_obs).
    """

    def __init__(self, n_features: int, hidden: int, window: int):
        super().__init__()
        self.window = window
        self.cell = nn.LSTMCell(n_features, hidden)
        self.W = nn.Linear(2 * hidden, hidden)  # acts on [h_{t-1}; c_{t-1}]
        self.V = nn.Linear(window, hidden, bias=False)  # acts on one feature's last `window` values
        self.u = nn.Linear(hidden, 1, bias=False)

    def init_state(self, batch_size: int, like: torch.Tensor) -> dict[str, torch.Tensor]:
        """Zero (h, c) and an empty history: the state before a sequence's first frame."""
        h = like.new_zeros(batch_size, self.cell.hidden_size)  # (B, hidden)
        return {"h": h, "c": h.clone(), "history": like.new_zeros(batch_size, 0, self.cell.input_size)}

    def forward(self, x: torch.Tensor,
                state: dict[str, torch.Tensor] | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """(B, T, K) inputs after ``state`` (None: a sequence's start) -> (B, T, hidden) latent states, new state."""
        B, T, K = x.shape
        if state is None:
            state = self.init_state(B, x)
        past = state["history"]  # (B, window-1, K): the frames before x; (B, 0, K) at the start
        if past.shape[1] == 0:
            past = x[:, :1].expand(B, self.window - 1, K)  # the first frame repeated before the start
        history = torch.cat([past, x], dim=1)  # (B, T+window-1, K)
        vx = self.V(history.unfold(1, self.window, 1))  # (B, T, K, window) -> (B, T, K, hidden)
        h, c = state["h"], state["c"]  # (B, hidden)
        states = []
        for t in range(T):
            query = self.W(torch.cat([h, c], dim=-1)).unsqueeze(1)  # (B, 1, hidden)
            alpha = self.u(torch.tanh(query + vx[:, t])).squeeze(-1).softmax(dim=-1)  # (B, K, hidden) -> (B, K)
            h, c = self.cell(K * alpha * x[:, t], (h, c))  # (B, hidden)
            states.append(h)
        kept = history[:, history.shape[1] - (self.window - 1):]  # (B, window-1, K): the last frames
        return torch.stack(states, dim=1), {"h": h, "c": c, "history": kept}  # (B, T, hidden)


class AttentionEncoder(nn.Module):
    """Kinematics (or events) feature extractor: input-attention LSTM, optionally bidirectional."""

    def __init__(self, n_features: int, hidden: int, window: int, bidirectional: bool):
        super().__init__()
        self.fwd = InputAttentionLSTM(n_features, hidden, window)
        self.bwd = InputAttentionLSTM(n_features, hidden, window) if bidirectional else None

    def init_state(self, batch_size: int, like: torch.Tensor) -> dict[str, torch.Tensor]:
        """The forward direction's start state (a causal encoder's only one)."""
        return self.fwd.init_state(batch_size, like)

    def forward(self, x: torch.Tensor, state: dict | None = None) -> tuple[torch.Tensor, dict | None]:
        """(B, T, K) after ``state`` -> (B, T, hidden * directions), the forward direction's new state
        (None when bidirectional: the backward direction reads the whole sequence)."""
        h, state = self.fwd(x, state)  # (B, T, hidden)
        if self.bwd is None:
            return h, state
        return torch.cat([h, self.bwd(x.flip(1))[0].flip(1)], dim=-1), None  # (B, T, 2*hidden)


class VisualEncoder(nn.Module):
    """Visual feature extractor: U-Net-encoder-style conv trunk per frame, then an LSTM.

    Parameters
    ----------
    in_channels : int
        4 (RGB + mask) or 3 (RGB).
    width, depth : int
        Trunk size, as in ``UNetEncoder``.
    hidden : int
        LSTM width n_vis (per direction).
    bidirectional : bool
        Bidirectional LSTM (non-causal model).
    grid : int
        The deepest map is average-pooled to ``grid`` x ``grid`` cells (1: its spatial mean).
    norm : bool
        Layer-normalise each frame's features before the LSTM (they are raw ReLU activations,
        thousands of them with a grid).
    """

    def __init__(self, in_channels: int, width: int, depth: int, hidden: int, bidirectional: bool, grid: int = 1,
                 norm: bool = False):
        super().__init__()
        self.trunk = UNetEncoder(in_channels, width, depth)
        self.grid = grid
        self.n_features = self.trunk.out_channels * grid * grid
        self.norm = nn.LayerNorm(self.n_features) if norm else nn.Identity()
        self.lstm = nn.LSTM(self.n_features, hidden, batch_first=True, bidirectional=bidirectional)

    def frame_features(self, images: torch.Tensor) -> torch.Tensor:
        """The trunk's per-frame output: (N, C, S, S) images -> (N, C' * grid**2), its deepest map
        average-pooled to grid x grid cells, channel-major."""
        deepest = self.trunk(images)[-1]  # (N, C', S', S')
        return nn.functional.adaptive_avg_pool2d(deepest, self.grid).flatten(1)  # (N, C', grid, grid) -> (N, F)

    def init_state(self, batch_size: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The LSTM's zero (h, c)."""
        return lstm_zeros(self.lstm, batch_size, like)

    def forward(self, x: torch.Tensor, state: tuple | None = None) -> tuple[torch.Tensor, tuple]:
        """(B, T, C, S, S) images after ``state`` -> (B, T, hidden * directions), the LSTM's (h, c)."""
        B, T = x.shape[:2]
        frames = self.frame_features(x.flatten(0, 1)).unflatten(0, (B, T))  # (B*T, C, S, S) -> (B, T, F)
        return self.read(frames, state)

    def read(self, frames: torch.Tensor, state: tuple | None = None) -> tuple[torch.Tensor, tuple]:
        """(B, T, F) per-frame features (:meth:`frame_features`) after ``state`` -> (B, T, hidden * directions),
        the LSTM's (h, c)."""
        return self.lstm(self.norm(frames), state)  # (B, T, hidden * directions)

    @torch.no_grad()
    def init_from_unet(self, unet: UNet) -> None:
        """Copy a trained UNet's encoder into the trunk (the mask channel's filters stay as they are).

        Parameters
        ----------
        unet : UNet
            An RGB segmentation U-Net whose encoder has this trunk's width and depth.
        """
        enc = unet.encoder
        if (enc.in_channels, enc.width, enc.depth) != (3, self.trunk.width, self.trunk.depth):
            raise ValueError(f"UNet encoder (in_channels {enc.in_channels}, width {enc.width}, depth {enc.depth}) "
                             f"does not match the trunk (3, {self.trunk.width}, {self.trunk.depth}); "
                             "set vis_width/vis_depth to the UNet's")
        state = enc.state_dict()
        first = "blocks.0.0.weight"  # (out, 3, 3, 3) in the UNet, (out, in_channels, 3, 3) here
        weight = self.trunk.state_dict()[first].clone()
        weight[:, :3] = state[first]
        self.trunk.load_state_dict({**state, first: weight})


class Encoder(nn.Module):
    """E: two FC maps H -> e1 and H -> e2, tanh."""

    def __init__(self, h_dim: int, e1_dim: int, e2_dim: int):
        super().__init__()
        self.to_e1 = nn.Linear(h_dim, e1_dim)
        self.to_e2 = nn.Linear(h_dim, e2_dim)

    def forward(self, H: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, T, h_dim) -> (B, T, e1_dim), (B, T, e2_dim)."""
        return torch.tanh(self.to_e1(H)), torch.tanh(self.to_e2(H))


class Estimator(nn.Module):
    """M: LSTM decoder over the e1 sequence (H for variant "na") and a per-frame linear read-out."""

    def __init__(self, in_dim: int, hidden: int, n_classes: int, bidirectional: bool):
        super().__init__()
        self.lstm = nn.LSTM(in_dim, hidden, batch_first=True, bidirectional=bidirectional)
        self.head = nn.Linear(hidden * (2 if bidirectional else 1), n_classes)

    def init_state(self, batch_size: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The LSTM's zero (h, c)."""
        return lstm_zeros(self.lstm, batch_size, like)

    def forward(self, x: torch.Tensor, state: tuple | None = None) -> tuple[torch.Tensor, tuple]:
        """(B, T, in_dim) after ``state`` -> (B, T, n_classes) logits, the LSTM's (h, c)."""
        h, state = self.lstm(x, state)  # (B, T, hidden*directions)
        return self.head(h), state  # (B, T, n_classes)


class StreamingMixin:
    """``step``, one frame of a model's ``stream(batch, state) -> (outputs, state)``."""

    def step(self, frame: dict[str, torch.Tensor], state=None) -> tuple[dict[str, torch.Tensor], object]:
        """One frame of B sequences: inputs without the T axis (``"kin"`` (B, K), ``"vis"`` (B, C, S, S) ...)
        after ``state`` (None: their start) -> per-frame outputs (B, D) and the state after the frame."""
        out, state = self.stream({k: v.unsqueeze(1) for k, v in frame.items()}, state)  # (B, 1, ...)
        return {k: v.squeeze(1) for k, v in out.items()}, state


def lstm_zeros(lstm: nn.LSTM, batch_size: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The zero (h, c) of an ``nn.LSTM``: (layers * directions, B, hidden) each."""
    h = like.new_zeros(lstm.num_layers * (2 if lstm.bidirectional else 1), batch_size, lstm.hidden_size)
    return h, h.clone()


class StiseNet(StreamingMixin, nn.Module):
    """The StiseNet model: feature extractors, E, M, psi, R (P1) and f1, f2, D (P2).

    Parameters
    ----------
    config : StiseNetConfig
        Sizes, modalities, variant, causality.
    unet : UNet, optional
        A trained RGB segmentation U-Net. It is frozen, kept out of P1 and P2, and computes the
        mask channel: ``batch["vis"]`` may then be RGB (B, T, 3, S, S) or RGB + anything
        (B, T, 4, S, S), whose channel 3 is replaced by the predicted mask. To also initialise
        the visual trunk from it, call ``model.extractors["vis"].init_from_unet(unet)``.

    Notes
    -----
    Absent components (per variant) are ``None``: "no" has ``D = None``; "na" has
    ``E = R = psi = f1 = f2 = D = None`` and M reads H. A causal model also streams
    (``init_state``, ``stream``, ``step``; see the module notes).
    """

    def __init__(self, config: StiseNetConfig, unet: UNet | None = None):
        super().__init__()
        self.config = cfg = config
        bidirectional = not cfg.causal
        if unet is not None:
            if "vis" not in cfg.modalities or cfg.in_channels != 4:
                raise ValueError("a UNet computes the mask channel: it needs 'vis' in modalities and in_channels=4; "
                                 "drop the UNet otherwise")
            if unet.encoder.in_channels != 3 or unet.n_classes != len(PAPER_CLASSES):
                raise ValueError(f"the UNet must map RGB to the {len(PAPER_CLASSES)} paper classes {PAPER_CLASSES}; "
                                 f"got in_channels {unet.encoder.in_channels}, n_classes {unet.n_classes}")
            unet.freeze()
        self.unet = unet
        builders = {
            "vis": lambda: VisualEncoder(cfg.in_channels, cfg.vis_width, cfg.vis_depth, cfg.n_vis, bidirectional,
                                         cfg.vis_grid, cfg.vis_norm),
            "kin": lambda: AttentionEncoder(cfg.kin_dim, cfg.n_kin, cfg.t_obs, bidirectional),
            "evt": lambda: AttentionEncoder(cfg.evt_dim, cfg.n_evt, cfg.t_obs, bidirectional),
        }
        self.extractors = nn.ModuleDict({m: builders[m]() for m in cfg.modalities})
        self.E = self.R = self.psi = self.f1 = self.f2 = self.D = None
        if cfg.variant == "na":
            self.M = Estimator(cfg.h_dim, cfg.m_hidden, cfg.n_classes, bidirectional)
            return
        self.E = Encoder(cfg.h_dim, cfg.e1_dim, cfg.e2_dim)
        self.M = Estimator(cfg.e1_dim, cfg.m_hidden, cfg.n_classes, bidirectional)
        self.psi = nn.Dropout(cfg.psi)
        self.R = nn.Linear(cfg.e1_dim + cfg.e2_dim, cfg.h_dim)
        self.f1 = nn.Sequential(nn.Linear(cfg.e1_dim, cfg.e2_dim), nn.Tanh())
        self.f2 = nn.Sequential(nn.Linear(cfg.e2_dim, cfg.e1_dim), nn.Tanh())
        if cfg.variant == "stisenet":
            self.D = nn.Sequential(
                nn.Linear(cfg.e1_dim, cfg.d_hidden), nn.ReLU(), nn.Linear(cfg.d_hidden, cfg.n_techniques)
            )

    def p1_modules(self) -> dict[str, nn.Module]:
        """The predictor side P1, by name: every feature extractor, E, M, R (those present)."""
        modules = {f"extractors.{m}": e for m, e in self.extractors.items()}
        modules["M"] = self.M
        if self.E is not None:
            modules |= {"E": self.E, "R": self.R}
        return modules

    def p2_modules(self) -> dict[str, nn.Module]:
        """The adversary side P2, by name: f1, f2, D (those present; empty for "na")."""
        return {name: m for name, m in (("f1", self.f1), ("f2", self.f2), ("D", self.D)) if m is not None}

    def p1_parameters(self) -> list[nn.Parameter]:
        """Parameters of ``p1_modules``, the predictor side's optimizer group."""
        return [p for module in self.p1_modules().values() for p in module.parameters()]

    def p2_parameters(self) -> list[nn.Parameter]:
        """Parameters of ``p2_modules``, the adversary side's optimizer group."""
        return [p for module in self.p2_modules().values() for p in module.parameters()]

    def init_state(self, batch_size: int) -> dict:
        """The state of B sequences before their first frame, for ``stream`` and ``step`` (causal models only).

        Returns
        -------
        dict
            Per modality its extractor's state (``"vis"``: the LSTM's (h, c); ``"kin"``, ``"evt"``:
            ``{"h", "c", "history"}``), and ``"M"``: the estimator's (h, c).
        """
        require_causal(self.config)
        like = next(self.parameters())
        state = {name: extractor.init_state(batch_size, like) for name, extractor in self.extractors.items()}
        return state | {"M": self.M.init_state(batch_size, like)}

    def stream(self, batch: dict[str, torch.Tensor], state: dict | None = None) -> tuple[dict[str, torch.Tensor], dict]:
        """Run T more frames of B sequences on from ``state`` (causal models only).

        Parameters
        ----------
        batch : dict of str to torch.Tensor
            The next frames, (B, T, ...) as for ``forward``.
        state : dict, optional
            The state after the frames before (``stream``/``step`` output, or ``init_state``);
            None: the sequences start here.

        Returns
        -------
        outputs : dict of str to torch.Tensor
            As ``forward``'s, for these T frames.
        state : dict
            The state after them.
        """
        require_causal(self.config)
        return self._run(batch, state)

    def features(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Run the feature extractors and concatenate them into H.

        Parameters
        ----------
        batch : dict of str to torch.Tensor
            ``"vis"`` (B, T, C, S, S) float in [0, 1] (RGB, then the mask channel of
            ``unet.mask_to_channel``), ``"kin"`` (B, T, K), ``"evt"`` (B, T, E), for the configured
            modalities (other keys are ignored; integer tensors are cast to float).

        Returns
        -------
        torch.Tensor
            H, (B, T, config.h_dim).
        """
        return self._features(batch, {})[0]

    def _features(self, batch: dict[str, torch.Tensor], state: dict) -> tuple[torch.Tensor, dict]:
        """H (B, T, h_dim) after ``state`` (its extractors' entries; missing: the start), and their new states."""
        self._check_inputs(batch)
        features, new = [], {}
        for name, extractor in self.extractors.items():
            x = batch[name].float()
            if name == "vis" and self.unet is not None:
                x = self._with_predicted_mask(x)  # (B, T, 4, S, S)
            h, new[name] = extractor(x, state.get(name))  # (B, T, n_<name> * directions)
            features.append(h)
        return torch.cat(features, dim=-1), new  # (B, T, h_dim)

    def adversaries(self, e1: torch.Tensor, e2: torch.Tensor) -> dict[str, torch.Tensor]:
        """P2's outputs on given codes.

        Returns
        -------
        dict of str to torch.Tensor
            ``"f1"`` = f1(e1) (B, T, e2_dim), ``"f2"`` = f2(e2) (B, T, e1_dim) and, when D exists,
            ``"d_logits"`` = D(e1) (B, T, n_techniques).
        """
        out = {"f1": self.f1(e1), "f2": self.f2(e2)}
        if self.D is not None:
            out["d_logits"] = self.D(e1)
        return out

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Run the whole model.

        Parameters
        ----------
        batch : dict of str to torch.Tensor
            Model inputs, see ``features``.

        Returns
        -------
        dict of str to torch.Tensor
            ``"logits"`` (B, T, n_classes) and ``"H"`` (B, T, h_dim); unless variant "na" also
            ``"e1"`` (B, T, e1_dim), ``"e2"`` (B, T, e2_dim), ``"recon"`` = R([psi(e1), e2])
            (B, T, h_dim), ``"f1"``, ``"f2"`` and, for "stisenet", ``"d_logits"`` (see ``adversaries``).
        """
        return self._run(batch, None)[0]

    def _run(self, batch: dict[str, torch.Tensor], state: dict | None) -> tuple[dict[str, torch.Tensor], dict]:
        """``forward``'s outputs after ``state`` (None: the start), and the state after the batch's frames."""
        state = state or {}
        H, new = self._features(batch, state)  # (B, T, h_dim)
        if self.E is None:
            logits, new["M"] = self.M(H, state.get("M"))
            return {"H": H, "logits": logits}, new
        e1, e2 = self.E(H)  # (B, T, e1_dim), (B, T, e2_dim)
        recon = self.R(torch.cat([self.psi(e1), e2], dim=-1))  # (B, T, e1_dim+e2_dim) -> (B, T, h_dim)
        logits, new["M"] = self.M(e1, state.get("M"))  # (B, T, n_classes)
        return {"H": H, "e1": e1, "e2": e2, "logits": logits, "recon": recon, **self.adversaries(e1, e2)}, new

    def _with_predicted_mask(self, vis: torch.Tensor) -> torch.Tensor:
        rgb = vis[:, :, :3]  # (B, T, 3, S, S)
        mask = self.unet.predict(rgb.flatten(0, 1))  # (B*T, S, S) paper class ids
        channel = mask_to_channel(mask).unflatten(0, rgb.shape[:2]).unsqueeze(2)  # (B, T, 1, S, S)
        return torch.cat([rgb, channel], dim=2)  # (B, T, 4, S, S)

    def _check_inputs(self, batch: dict[str, torch.Tensor]) -> None:
        cfg = self.config
        missing = [m for m in cfg.modalities if m not in batch]
        if missing:
            raise ValueError(f"batch lacks {missing}: this model reads {list(cfg.modalities)}; "
                             "add them or build the model with other modalities")
        S = cfg.image_size
        vis_channels = (3, 4) if self.unet is not None else (cfg.in_channels,)
        for m in cfg.modalities:
            shape = tuple(batch[m].shape)
            if m == "vis":
                ok = len(shape) == 5 and shape[2] in vis_channels and shape[3:] == (S, S)
                expected = f"(B, T, {' or '.join(map(str, vis_channels))}, {S}, {S})"
            else:
                width = cfg.kin_dim if m == "kin" else cfg.evt_dim
                ok = len(shape) == 3 and shape[2] == width
                expected = f"(B, T, {width})"
            if not ok:
                raise ValueError(f"batch['{m}'] has shape {shape}, expected {expected}; fix the input or the config")
        leading = {tuple(batch[m].shape[:2]) for m in cfg.modalities}
        if len(leading) > 1:
            raise ValueError(f"modalities disagree on (B, T): {sorted(leading)}; synchronise the streams first")
