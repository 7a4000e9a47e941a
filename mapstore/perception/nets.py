"""The networks: one U-Net trunk (segmenter and, with a three-channel head, the localizer) and the
detector's sign classifier; tensors, safetensors weights and inference copies.
"""

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from mapstore.errors import BadInput
from mapstore.taxonomy import DET_CLASSES, SEG_CLASSES

MODELS_DIR = Path(__file__).resolve().parents[1] / "models"   # mapstore/models: the shipped weights


SEG_INPUT = (320, 180)  # width, height the segmenter sees


CROP = 32  # detector classifier input size


def _block(cin, cout, stride=1):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
                         nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class SegNet(nn.Module):
    """A small U-Net: 320x180 RGB in, class logits at 160x90 out (about 0.3 M parameters)."""

    def __init__(self, n_classes=len(SEG_CLASSES), width=16):
        super().__init__()
        w = width
        self.e1 = _block(3, w, 2)        # 1/2
        self.e2 = _block(w, 2 * w, 2)    # 1/4
        self.e3 = _block(2 * w, 4 * w, 2)  # 1/8
        self.e4 = _block(4 * w, 6 * w, 2)  # 1/16
        self.d3 = _block(6 * w + 4 * w, 4 * w)
        self.d2 = _block(4 * w + 2 * w, 2 * w)
        self.d1 = _block(2 * w + w, w)
        self.head = nn.Conv2d(w, n_classes, 1)

    def trunk(self, x):
        """The encoder-decoder's last features (before the head), at half the input's resolution."""
        e1 = self.e1(x)
        e2 = self.e2(e1)
        e3 = self.e3(e2)
        e4 = self.e4(e3)
        d3 = self.d3(torch.cat([F.interpolate(e4, size=e3.shape[-2:], mode="bilinear", align_corners=False), e3], 1))
        d2 = self.d2(torch.cat([F.interpolate(d3, size=e2.shape[-2:], mode="bilinear", align_corners=False), e2], 1))
        return self.d1(torch.cat([F.interpolate(d2, size=e1.shape[-2:], mode="bilinear", align_corners=False), e1], 1))

    def forward(self, x):
        return self.head(self.trunk(x))


class SignNet(nn.Module):
    """A small CNN classifying 32x32 crops into the sign classes and background."""

    def __init__(self, n_classes=len(DET_CLASSES)):
        super().__init__()
        self.f = nn.Sequential(_block(3, 24), nn.MaxPool2d(2), _block(24, 48), nn.MaxPool2d(2), _block(48, 96),
                               nn.AdaptiveAvgPool2d(2))
        self.head = nn.Sequential(nn.Flatten(), nn.Dropout(0.2), nn.Linear(96 * 4, 128), nn.ReLU(inplace=True),
                                  nn.Linear(128, n_classes))

    def forward(self, x):
        return self.head(self.f(x))


def to_tensor(bgr_images):
    """uint8 BGR images (N, H, W, 3) to a float tensor (N, 3, H, W) in RGB, 0..1."""
    arr = np.ascontiguousarray(np.asarray(bgr_images)[..., ::-1]).astype(np.float32) / 255.0
    return torch.from_numpy(arr).permute(0, 3, 1, 2).contiguous()


def save_model(model, path, card):
    """Weights as safetensors and a JSON card beside them (``path`` without suffix)."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path.with_suffix(".safetensors")))
    path.with_suffix(".json").write_text(json.dumps(card, indent=1, default=str))


def load_weights(model, path):
    """Load safetensors weights into ``model``; a corrupt or foreign file is a clear BadInput."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if path.suffix != ".safetensors":
        path = path.with_suffix(".safetensors")
    if not path.exists():
        raise BadInput(f"no model weights at {path}; train them with mapstore train")
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise BadInput(f"{path.name} is not a readable safetensors file ({e})") from None
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise BadInput(f"{path.name} does not hold weights of a {type(model).__name__} "
                       f"({str(e).splitlines()[0][:160]})") from None
    model.eval()
    card = path.with_suffix(".json")
    return json.loads(card.read_text()) if card.exists() else {}


def for_inference(model):
    """An evaluation copy of ``model`` for CPU inference: each convolution's batch norm folded into it
    (torch's fuse_conv_bn_eval) and activations in channels-last layout, which oneDNN's convolutions run
    about twice as fast on small crops. Outputs agree with the model's to float rounding."""
    import copy

    from torch.nn.utils.fusion import fuse_conv_bn_eval

    m = copy.deepcopy(model).eval()
    for seq in [x for x in m.modules() if isinstance(x, nn.Sequential)]:
        for i in range(len(seq) - 1):
            if isinstance(seq[i], nn.Conv2d) and isinstance(seq[i + 1], nn.BatchNorm2d):
                seq[i], seq[i + 1] = fuse_conv_bn_eval(seq[i], seq[i + 1]), nn.Identity()
    return m.to(memory_format=torch.channels_last)
