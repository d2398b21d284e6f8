"""The image encoder of shape abstraction (StructureNet section 6.4): torchvision's
ResNet-18 whose last layer regresses the box VAE's latent code.

torchvision is an optional extra (``pip install 'partgraph[image]'``); only its model
definition is used, none of its compiled operators. From scratch by default;
:func:`load_init_weights` starts from a user's state dict (an ImageNet ``resnet18``
checkpoint, say): every layer but the classifier ``fc`` (whose size is the latent's
here) must match. Nothing is ever downloaded.

Inputs are greyscale images (B, H, W) uint8 or float in [0, 1], H = W >= 64; they are
repeated over the 3 colour channels and normalised with the ImageNet mean and std (what
ImageNet weights expect; harmless from scratch).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import torch
from torch import Tensor, nn

from partgraph.errors import PartgraphError, first_line

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MIN_IMAGE_SIZE = 64
"""ResNet-18 halves the image five times: from 64 pixels on its last block still sees
2 x 2 cells, so training batch norm has more than one value a channel even when a batch
holds one shape (the last batch of an epoch may)."""

_SHIM_LIBRARY = None
"""Keeps the operator schemas of :func:`_import_resnet18` alive (a torch Library
deregisters what it defined when it is garbage collected)."""


class ImageEncoderError(PartgraphError, RuntimeError):
    """The image encoder cannot be built or initialised; the message says why."""


def _import_resnet18():
    """``torchvision.models.resnet18``.

    A torchvision wheel built for another torch (PyPI's CUDA build beside a CPU torch)
    cannot load its compiled operators; torchvision 0.28 then fails at import, because
    it registers fake kernels for ``nms`` and ``qnms`` unconditionally. The model code
    needs none of them: declare the two schemas and import again."""
    global _SHIM_LIBRARY
    try:
        from torchvision.models import resnet18
    except ModuleNotFoundError:
        raise ImageEncoderError(
            "image input needs torchvision: pip install 'partgraph[image]'"
        ) from None
    except RuntimeError as exc:
        if "torchvision::" not in str(exc) or _SHIM_LIBRARY is not None:
            raise
        for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
            del sys.modules[name]
        _SHIM_LIBRARY = torch.library.Library("torchvision", "FRAGMENT")
        for op in ("nms", "qnms"):
            _SHIM_LIBRARY.define(f"{op}(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
        from torchvision.models import resnet18
    return resnet18


def torchvision_available() -> bool:
    """Whether the image encoder can be built here (torchvision importable)."""
    try:
        _import_resnet18()
    except ImageEncoderError:
        return False
    return True


class ImageEncoder(nn.Module):
    """Greyscale images (B, S, S) -> codes (B, out): ResNet-18 with ``fc`` of size ``out``."""

    def __init__(self, out: int) -> None:
        super().__init__()
        self.out = out
        self.resnet = _import_resnet18()(num_classes=out)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))

    def forward(self, images: Tensor) -> Tensor:
        """``images`` (B, S, S), uint8 or float in [0, 1] -> (B, out)."""
        x = images.to(self.mean.device)
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        x = (x.unsqueeze(1).expand(-1, 3, -1, -1) - self.mean) / self.std
        return self.resnet(x)


def load_init_weights(encoder: ImageEncoder, path: str | os.PathLike) -> None:
    """Load a ResNet-18 state dict from ``path`` (a plain state dict, or one under a
    ``state_dict`` / ``model`` key) into ``encoder``, all but ``fc``; ImageEncoderError
    naming the file and the missing, unexpected or mis-shaped keys."""
    path = Path(path)
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ImageEncoderError(f"{path}: no such weights file") from None
    except Exception as exc:  # torch raises many types for a file that is not a state dict
        reason = first_line(exc)
        raise ImageEncoderError(f"{path}: cannot read the weights ({reason})") from None
    for key in ("state_dict", "model"):
        if isinstance(raw, dict) and isinstance(raw.get(key), dict):
            raw = raw[key]
    if not isinstance(raw, dict) or not all(isinstance(v, Tensor) for v in raw.values()):
        raise ImageEncoderError(f"{path}: not a state dict of tensors ({type(raw).__name__})")
    weights = {k.removeprefix("module."): v for k, v in raw.items() if not k.startswith("fc.")}
    own = {k: v for k, v in encoder.resnet.state_dict().items() if not k.startswith("fc.")}
    missing = sorted(set(own) - set(weights))
    unexpected = sorted(set(weights) - set(own))
    shapes = sorted(k for k in set(own) & set(weights) if own[k].shape != weights[k].shape)
    problems = [
        f"{what} {', '.join(keys[:4])}{' ...' if len(keys) > 4 else ''} ({len(keys)})"
        for what, keys in (("missing", missing), ("unexpected", unexpected), ("shape of", shapes))
        if keys
    ]
    if problems:
        raise ImageEncoderError(
            f"{path}: not ResNet-18 weights: " + "; ".join(problems) + " (fc is always skipped)"
        )
    encoder.resnet.load_state_dict(weights, strict=False)
