"""A small U-Net for the paper's scene segmentation, and the mask helpers around it.

The paper segments each frame into "tissue" and "surgical instrument" with a frozen U-Net and
appends the mask to the RGB image as a fourth channel. Our masks carry six ids (docs/format.md:
0 background, 1 tissue, 2 left instrument, 3 right instrument, 4 needle, 5 thread); we keep a
background class (pixels that are neither, e.g. outside the tissue pad) and fold the needle and
the thread into "instrument": they are rigid or thin objects held by the instruments, the
classes a real scene segmentation model would not separate from them. So the U-Net predicts
three paper classes (0 background, 1 tissue, 2 instrument) and the mask channel is the class id
scaled to [0, 1] (0, 0.5, 1).

Normalisation is GroupNorm, not BatchNorm: statistics stay within one frame, so the visual trunk
(which shares this encoder) is causal in training too, and a frozen U-Net holds no running
statistics that could drift.

A frozen U-Net keeps the masks it predicted while a trial's frames are read once
(:func:`keeping_masks`; at most :data:`MASKS_KEPT_BYTES`, newest last), by a digest of its weights,
device and the input batch: every model that shares the U-Net, and every seed of
an experiment scored in one process, reads a video's masks once. Predicting a mask is most of what
reading a frame costs (about three quarters at 64x64, the rest the visual trunk).
"""

import contextlib
import hashlib
import math
from collections import OrderedDict

import numpy as np
import torch
from torch import nn

SIM_CLASSES = ("background", "tissue", "left_instrument", "right_instrument", "needle", "thread")
PAPER_CLASSES = ("background", "tissue", "instrument")
SIM_TO_PAPER = (0, 1, 2, 2, 2, 2)  # index: sim class id, value: paper class id


def to_paper_classes(mask: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Map simulator segmentation ids to the paper's classes.

    Parameters
    ----------
    mask : numpy.ndarray or torch.Tensor
        Integer class ids of ``SIM_CLASSES`` (0..5), any shape.

    Returns
    -------
    numpy.ndarray or torch.Tensor
        Same shape and array type, uint8 ids of ``PAPER_CLASSES``: background 0, tissue 1,
        instrument 2 (left/right instrument, needle and thread).
    """
    if mask.min() < 0 or mask.max() >= len(SIM_TO_PAPER):
        raise ValueError(f"mask ids must lie in 0..{len(SIM_TO_PAPER) - 1} ({', '.join(SIM_CLASSES)}), "
                         f"got {int(mask.min())}..{int(mask.max())}; pass the dataset's raw mask")
    if isinstance(mask, torch.Tensor):
        return torch.tensor(SIM_TO_PAPER, dtype=torch.uint8, device=mask.device)[mask.long()]
    return np.asarray(SIM_TO_PAPER, dtype=np.uint8)[mask]


def mask_to_channel(paper_mask: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Turn paper class ids (0..2) into the float32 fourth image channel (0, 0.5, 1)."""
    scale = 1.0 / (len(PAPER_CLASSES) - 1)
    if isinstance(paper_mask, torch.Tensor):
        return paper_mask.float() * scale
    return np.asarray(paper_mask, dtype=np.float32) * np.float32(scale)


class ConvBlock(nn.Sequential):
    """Two 3x3 conv - GroupNorm - ReLU layers; the first conv is ``block[0]``."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__(
            nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False),
            nn.GroupNorm(math.gcd(out_channels, 8), out_channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False),
            nn.GroupNorm(math.gcd(out_channels, 8), out_channels),
            nn.ReLU(inplace=True),
        )


class UNetEncoder(nn.Module):
    """The contracting path: ``depth`` conv blocks of width ``width * 2**i``, 2x2 max-pool between.

    Parameters
    ----------
    in_channels : int
        Image channels (3 for the segmentation U-Net, 4 for StiseNet's visual trunk).
    width : int
        Channels of the first level.
    depth : int
        Number of levels; the input side must be divisible by ``2**(depth - 1)``.
    """

    def __init__(self, in_channels: int, width: int, depth: int):
        super().__init__()
        if min(in_channels, width, depth) < 1:
            raise ValueError(f"UNetEncoder needs positive in_channels, width, depth; "
                             f"got {in_channels}, {width}, {depth}")
        self.in_channels, self.width, self.depth = in_channels, width, depth
        widths = [width * 2**i for i in range(depth)]
        self.blocks = nn.ModuleList(ConvBlock(c_in, c_out) for c_in, c_out in zip([in_channels, *widths[:-1]], widths))
        self.pool = nn.MaxPool2d(2)

    @property
    def out_channels(self) -> int:
        """Channels of the deepest feature map."""
        return self.width * 2 ** (self.depth - 1)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Return the feature map of every level, shallowest first.

        Parameters
        ----------
        x : torch.Tensor
            (N, in_channels, H, W) images.

        Returns
        -------
        list of torch.Tensor
            ``depth`` maps, level i of shape (N, width * 2**i, H / 2**i, W / 2**i).
        """
        side = 2 ** (self.depth - 1)
        if x.shape[-2] % side or x.shape[-1] % side:
            raise ValueError(f"image side {tuple(x.shape[-2:])} is not divisible by 2**(depth-1) = {side}; "
                             "resize the input")
        features = []
        for i, block in enumerate(self.blocks):
            x = block(x if i == 0 else self.pool(x))  # (N, width*2^i, H/2^i, W/2^i)
            features.append(x)
        return features


class UNet(nn.Module):
    """U-Net (Ronneberger et al.) for background / tissue / instrument segmentation.

    Parameters
    ----------
    in_channels : int
        Input channels (RGB: 3).
    n_classes : int
        Output classes (``len(PAPER_CLASSES)``).
    width : int
        Channels of the first level; level i has ``width * 2**i``.
    depth : int
        Number of levels (``depth - 1`` poolings).

    Notes
    -----
    ``encoder`` is the part StiseNet's visual trunk copies
    (``VisualEncoder.init_from_unet``). After ``freeze()`` the module ignores ``train()``: it
    stays in eval mode with no trainable parameter, whatever its parent does.
    """

    def __init__(self, in_channels: int = 3, n_classes: int = len(PAPER_CLASSES), width: int = 16, depth: int = 4):
        super().__init__()
        self.frozen = False
        self.encoder = UNetEncoder(in_channels, width, depth)
        deep_to_shallow = [width * 2**i for i in reversed(range(1, depth))]
        self.up = nn.ModuleList(nn.ConvTranspose2d(c, c // 2, 2, stride=2) for c in deep_to_shallow)
        self.decode = nn.ModuleList(ConvBlock(c, c // 2) for c in deep_to_shallow)
        self.head = nn.Conv2d(width, n_classes, 1)

    @property
    def n_classes(self) -> int:
        return self.head.out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Per-pixel class logits: (N, in_channels, H, W) -> (N, n_classes, H, W)."""
        *skips, x = self.encoder(x)  # deepest: (N, width*2^(depth-1), H/2^(depth-1), W/2^(depth-1))
        for up, decode, skip in zip(self.up, self.decode, reversed(skips)):
            x = decode(torch.cat([up(x), skip], dim=1))  # (N, c, h, w) -> (N, c/2, 2h, 2w)
        return self.head(x)  # (N, n_classes, H, W)

    @torch.no_grad()
    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """Per-pixel class ids: (N, in_channels, H, W) -> (N, H, W) int64.

        Once frozen, and inside :func:`keeping_masks`, a batch predicted before by the same weights
        on the same device is answered from the kept masks (the same ids, bit for bit: the key is
        the weights' and the batch's bytes)."""
        if not (self.frozen and _keeping and self.n_classes <= 256):
            return self(x).argmax(dim=1)  # (N, H, W)
        digest = hashlib.sha1(weights_digest(self).encode())
        digest.update(f"{x.device}{next(self.parameters()).device}{x.dtype}{tuple(x.shape)}".encode())
        digest.update(x.detach().cpu().contiguous().numpy().tobytes())
        key = digest.hexdigest()
        kept = _MASKS.get(key)
        if kept is None:
            kept = self(x).argmax(dim=1).to(torch.uint8).cpu()  # (N, H, W); ids < n_classes <= 255
            _keep_mask(key, kept)
        else:
            _MASKS.move_to_end(key)
        return kept.to(device=x.device, dtype=torch.int64)

    def freeze(self) -> "UNet":
        """Stop all training of this model: no parameter requires grad and it stays in eval mode."""
        self.requires_grad_(False)
        self.frozen = True
        return self.eval()

    def train(self, mode: bool = True) -> "UNet":
        return super().train(mode and not self.frozen)


def weights_digest(*modules: nn.Module | None, salt: str = "") -> str:
    """A digest of the modules' weights (None: skipped) and `salt`: equal only for equal weights.
    Hashed anew on every call, so it follows any change to a weight."""
    digest = hashlib.sha1(salt.encode())
    for module in (m for m in modules if m is not None):
        for name, tensor in module.state_dict().items():
            digest.update(name.encode())
            digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


#: The masks frozen U-Nets predicted in this process: key -> (N, H, W) uint8 CPU ids, newest last.
_MASKS: OrderedDict[str, torch.Tensor] = OrderedDict()
#: At most this many bytes of masks are kept (about 250 000 frames at 64x64); the oldest go first.
MASKS_KEPT_BYTES = 1 << 30
_kept_bytes = 0
_keeping = False  # inside keeping_masks()


@contextlib.contextmanager
def keeping_masks():
    """Within this block frozen U-Nets keep the masks they predict and answer repeated batches
    from them. :func:`stisenet.windows.compute_visual_features` (reading every frame of a trial once,
    to train on frozen features or to score) opens it; training on images does not, since its
    batches seldom repeat."""
    global _keeping
    before, _keeping = _keeping, True
    try:
        yield
    finally:
        _keeping = before


def clear_masks() -> None:
    """Forget every kept mask."""
    global _kept_bytes
    _MASKS.clear()
    _kept_bytes = 0


def _keep_mask(key: str, mask: torch.Tensor) -> None:
    global _kept_bytes
    _MASKS[key] = mask
    _kept_bytes += mask.numel()
    while _kept_bytes > MASKS_KEPT_BYTES and len(_MASKS) > 1:
        _kept_bytes -= _MASKS.popitem(last=False)[1].numel()
