"""Kinematics-only baselines of the paper's Tables III/IV: a forward/bidirectional LSTM and a TCN.

Both read the same batches as StiseNet (``batch["kin"]``, (B, T, K) normalised kinematic
features) and return the same dict (``"logits"`` (B, T, C), ``"H"``), and they train through the
same trainer as StiseNet's non-adversarial variant: only P1, the loss ``L_M`` (cross-entropy).

- ``lstm`` (DiPietro et al. 2016): one LSTM layer over the window; forward-only when causal,
  bidirectional otherwise; a linear read-out per frame.
- ``tcn`` (after Lea et al. 2016): a stack of dilated 1-D convolution blocks (dilation 1, 2, 4,
  ..., residual, LayerNorm over channels at each frame, ReLU). When causal, every convolution is left-padded, so frame t
  sees frames <= t only; otherwise the padding is centred. A linear read-out per frame.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stisenet.config import StiseNetConfig
from stisenet.variants import BASELINES



class KinematicsLSTM(nn.Module):
    """Per-frame state logits from an LSTM over kinematic features."""

    def __init__(self, config: StiseNetConfig):
        super().__init__()
        self.config = config
        self.encoder = nn.LSTM(config.kin_dim, config.m_hidden, batch_first=True, bidirectional=not config.causal)
        self.head = nn.Linear(config.m_hidden * (1 if config.causal else 2), config.n_classes)

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        H, _ = self.encoder(batch["kin"])           # (B, T, hidden * directions)
        return {"logits": self.head(H), "H": H}     # (B, T, C)


class _TemporalBlock(nn.Module):
    def __init__(self, channels: int, dilation: int, kernel: int, causal: bool):
        super().__init__()
        self.pad = (dilation * (kernel - 1), 0) if causal else (dilation * (kernel - 1) // 2,) * 2
        self.conv = nn.Conv1d(channels, channels, kernel, dilation=dilation)
        self.norm = nn.LayerNorm(channels)  # per frame: normalising over time would leak the future

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, T) -> (B, C, T)
        y = self.norm(self.conv(F.pad(x, self.pad)).transpose(1, 2)).transpose(1, 2)
        return x + F.relu(y)


class KinematicsTCN(nn.Module):
    """Per-frame state logits from a dilated temporal convolution network over kinematic features."""

    def __init__(self, config: StiseNetConfig, levels: int = 4, kernel: int = 3):
        super().__init__()
        self.config = config
        c = config.m_hidden
        self.inp = nn.Conv1d(config.kin_dim, c, 1)
        self.blocks = nn.Sequential(*[_TemporalBlock(c, 2 ** i, kernel, config.causal) for i in range(levels)])
        self.head = nn.Linear(c, config.n_classes)

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        x = self.inp(batch["kin"].transpose(1, 2))   # (B, c, T)
        H = self.blocks(x).transpose(1, 2)           # (B, T, c)
        return {"logits": self.head(H), "H": H}


class Baseline(nn.Module):
    """A baseline in the shape the StiseNet trainer and :func:`stisenet.run.load_run` expect.

    ``p1_modules`` is the whole network, ``p2_modules`` is empty (trained like variant "na").
    """

    def __init__(self, config: StiseNetConfig):
        super().__init__()
        if config.variant not in BASELINES:
            raise ValueError(f"StiseNetConfig.variant is {config.variant!r}; baselines are {BASELINES}")
        if config.modalities != ("kin",):
            raise ValueError(f"the {config.variant} baseline reads kinematics only; set modalities to ('kin',)")
        self.config = config
        self.net = KinematicsLSTM(config) if config.variant == "lstm" else KinematicsTCN(config)

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return self.net(batch)

    def p1_modules(self) -> dict[str, nn.Module]:
        return {"net": self.net}

    def p2_modules(self) -> dict[str, nn.Module]:
        return {}

    def p1_parameters(self) -> list[nn.Parameter]:
        return list(self.net.parameters())

    def p2_parameters(self) -> list[nn.Parameter]:
        return []
