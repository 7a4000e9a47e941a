"""The networks: one U-Net trunk (segmenter and, with a three-channel head, the localizer) and the
detector's sign classifier; tensors, safetensors weights and inference copies.
"""

import contextlib
import json
import threading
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
        return self.trunk_end(*self.trunk_start(x))

    def trunk_start(self, x):
        """The encoder and the first decoder stage (what the localizer freezes): e1, e2 and d3."""
        e1 = self.e1(x)
        e2 = self.e2(e1)
        e3 = self.e3(e2)
        e4 = self.e4(e3)
        d3 = self.d3(torch.cat([F.interpolate(e4, size=e3.shape[-2:], mode="bilinear", align_corners=False), e3], 1))
        return e1, e2, d3

    def trunk_end(self, e1, e2, d3):
        """The last two decoder stages, from :meth:`trunk_start`'s features."""
        d2 = self.d2(torch.cat([F.interpolate(d3, size=e2.shape[-2:], mode="bilinear", align_corners=False), e2], 1))
        return self.d1(torch.cat([F.interpolate(d2, size=e1.shape[-2:], mode="bilinear", align_corners=False), e1], 1))

    def forward(self, x):
        return self.head(self.trunk(x))


def _conv(cin, cout, k=3, stride=1):
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


SPOT_WIDTH = 640   # frames are scaled to this width for the spotter: a 1280x720 dashcam at half size
SPOT_STRIDE = 4    # one heat-map cell every 4 pixels of the scaled frame


class SpotNet(nn.Module):
    """A small anchor-free sign spotter (CenterNet's design: a heat map of sign centres, a box size and a
    sub-cell offset at each cell), 1/4 of the scaled frame out; about 0.2 M parameters.

    It learns what a sign looks like from real frames, where the colour thresholds of the old proposals
    found a third of GTSDB's signs (dim, washed-out and grey signs)."""

    def __init__(self, width=16):
        super().__init__()
        w = width
        self.e1 = _conv(3, w, stride=2)                                               # 1/2
        self.e2 = nn.Sequential(_conv(w, 2 * w, stride=2), _conv(2 * w, 2 * w))        # 1/4
        self.e3 = nn.Sequential(_conv(2 * w, 4 * w, stride=2), _conv(4 * w, 4 * w))    # 1/8
        self.e4 = nn.Sequential(_conv(4 * w, 6 * w, stride=2), _conv(6 * w, 6 * w))    # 1/16
        self.d3 = _conv(6 * w + 4 * w, 4 * w, k=1)
        self.d2 = nn.Sequential(_conv(4 * w + 2 * w, 2 * w, k=1), _conv(2 * w, 2 * w))
        self.heat = nn.Conv2d(2 * w, 1, 1)
        self.box = nn.Conv2d(2 * w, 4, 1)   # log width, log height (in cells), x and y offsets in the cell
        nn.init.constant_(self.heat.bias, -4.0)   # CenterNet's prior: almost every cell is no sign centre

    def forward(self, x):
        e2 = self.e2(self.e1(x))
        e3 = self.e3(e2)
        e4 = self.e4(e3)
        d3 = self.d3(torch.cat([F.interpolate(e4, size=e3.shape[-2:], mode="nearest"), e3], 1))
        d2 = self.d2(torch.cat([F.interpolate(d3, size=e2.shape[-2:], mode="nearest"), e2], 1))
        # the two heads in float32 when the trunk runs in bfloat16: with its 8 bits, neighbouring cells'
        # heat ties into twin peaks and box sizes round by a percent; they are 1x1 convolutions, cheap
        with torch.autocast("cpu", enabled=False):
            d2 = d2.float()
            return torch.cat([self.heat(d2), self.box(d2)], 1)


REFINE_SIZE = 40   # the box refiner's input: a window of the candidate box, scaled to this square
REFINE_PAD = 0.5   # the window is the box grown by this share of its size on each side


class BoxNet(nn.Module):
    """The detector's box refiner: from a window around a spotted box (:data:`REFINE_PAD` of context on
    each side, :data:`REFINE_SIZE` square), the true box's corners as shares of the window.

    The spotter's boxes are a 4-pixel grid's guesses at 960 px wide: a sign 30 px across in a 1360 px
    frame is five heat-map cells, and a one-cell error in centre and size leaves it under IoU 0.5."""

    def __init__(self, w=24):
        super().__init__()
        self.f = nn.Sequential(_conv(3, w), nn.MaxPool2d(2), _conv(w, 2 * w), nn.MaxPool2d(2),
                               _conv(2 * w, 4 * w), nn.MaxPool2d(2), _conv(4 * w, 4 * w))   # 5x5 cells
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(4 * w * (REFINE_SIZE // 8) ** 2, 128), nn.ReLU(inplace=True),
                                  nn.Linear(128, 4))

    def forward(self, x):
        return self.head(self.f(x))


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


def weights_file(path, suffix):
    """``path``'s file of kind ``suffix`` (.safetensors or .json): ``model`` and ``model.safetensors`` both
    name the pair ``model.safetensors`` / ``model.json``; a dotted name (``detector.v2``) keeps its dot."""
    path = Path(path)
    stem = path.with_suffix("") if path.suffix in (".safetensors", ".json") else path
    return stem.with_name(stem.name + suffix)


def save_model(model, path, card):
    """Weights as safetensors and a JSON card beside them (``path`` without suffix)."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(weights_file(path, ".safetensors")))
    weights_file(path, ".json").write_text(json.dumps(card, indent=1, default=str))


def read_card(path):
    """The JSON card beside weights ``path`` (with or without suffix); {} when there is none."""
    card = weights_file(path, ".json")
    try:
        return json.loads(card.read_text()) if card.exists() else {}
    except ValueError as e:
        raise BadInput(f"{card.name} is not a readable model card ({e})") from None


def named_weights(weights, default, named):
    """The weights path a model option names: None (the shipped ``default``), a shipped name (a key of
    ``named``, the file stem its value), or a path of the user's."""
    if weights is None:
        return MODELS_DIR / default
    if str(weights) in named:
        return MODELS_DIR / named[str(weights)]
    path = Path(weights)
    if not (weights_file(path, ".safetensors").exists() or path.suffix == ".onnx"):
        choices = ", ".join(repr(n) for n in named)
        raise BadInput(f"no {default} named {str(weights)!r}: give one of the shipped ones ({choices}; or leave "
                       f"the option out for the default) or the path of weights (.safetensors) or a model (.onnx)")
    return path


def load_weights(model, path):
    """Load safetensors weights into ``model``; a corrupt or foreign file is a clear BadInput."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = weights_file(path, ".safetensors")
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
    return read_card(path)


def bf16_native():
    """Whether this CPU runs bfloat16 convolutions natively (AVX512-BF16 or AMX, through oneDNN): there
    they take about half the time of float32; elsewhere bfloat16 would be emulated and slower."""
    try:
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):   # a torch without the check: assume not
        return False


_threads_lock = threading.Lock()
_threads_held = {"n": 0, "saved": None}


@contextlib.contextmanager
def one_thread_each(workers):
    """torch and OpenCV on one thread each while ``workers`` threads run networks side by side (each would
    otherwise start its own pool of threads on the same cores); their counts are restored when the last such
    block ends (two drives' detect steps may overlap on one Dask worker). With one worker, nothing changes."""
    if workers <= 1:
        yield
        return
    import cv2

    with _threads_lock:
        if _threads_held["n"] == 0:
            _threads_held["saved"] = (torch.get_num_threads(), cv2.getNumThreads())
            torch.set_num_threads(1)
            cv2.setNumThreads(1)
        _threads_held["n"] += 1
    try:
        yield
    finally:
        with _threads_lock:
            _threads_held["n"] -= 1
            if _threads_held["n"] == 0:
                threads, cv_threads = _threads_held["saved"]
                torch.set_num_threads(threads)
                cv2.setNumThreads(cv_threads)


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
