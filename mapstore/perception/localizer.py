"""The pixel-wise 3D localization network (step B.1.3): lateral, height and depth of every pixel, in metres.

A BTS-like encoder-decoder: the segmenter's U-Net with a three-channel head.
It is trained on the store's own geometric layer: every registered reference
image, labelled at its keypoints with their 3D points in that camera's frame
(x lateral, y height, downward, z depth); pixels without a keypoint are
masked out of the loss. Fine-tuning starts from the shipped segmenter's
weights and freezes its encoder and first decoder stage, so it trains in
minutes on a CPU.
"""

import json
import math

import cv2
import numpy as np
import torch

from mapstore.errors import BadInput
from mapstore.perception.nets import MODELS_DIR, SEG_INPUT, SegNet, load_weights, to_tensor
from mapstore.perception.training import Schedule, fit_net
from mapstore.store.colmap import load_model
from mapstore.store.folders import own_file

OUT_SIZE = (SEG_INPUT[0] // 2, SEG_INPUT[1] // 2)   # (w, h) of the output map


RANGES = [(0, 10), (10, 25), (25, 50), (50, 100)]   # the paper's table


FROZEN = ("e1", "e2", "e3", "e4", "d3")


class LocNet(SegNet):
    """SegNet with three outputs a pixel: (lateral, height, depth) in metres in the camera frame.

    The head predicts log depth and the lateral and height offsets as
    fractions of depth. A convolution cannot tell where in the image it is,
    and lateral/depth is mostly the pixel's column (its ray), so the head also
    sees two coordinate planes.
    """

    def __init__(self):
        super().__init__(n_classes=3)
        self.head = torch.nn.Conv2d(self.head.in_channels + 2, 3, 1)

    def forward(self, x):
        return self.head_of(self.trunk(x))

    def head_of(self, d1):
        """The three outputs from the trunk's last features."""
        n, _, h, w = d1.shape
        gy, gx = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        o = self.head(torch.cat([d1, gx.expand(n, 1, h, w), gy.expand(n, 1, h, w)], 1))
        z = torch.exp(o[:, 2:3].clamp(-3, 6) + 2.5)
        return torch.cat([o[:, 0:1] * z, o[:, 1:2] * z, z], 1)


def training_set(store, rec=None):
    """Images and label maps from the geometric layer: x (N, H, W, 3) uint8, y (N, 3, h, w) float, mask (N, h, w)."""
    if rec is None:
        rec, _, _ = load_model(store)
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if not images:
        raise BadInput("the geometric layer has no registered images to learn from")
    w, h = OUT_SIZE
    xs, ys, ms, names = [], [], [], []
    for im in images:
        img = cv2.imread(str(own_file(store.path, im.name)))
        if img is None:
            continue
        R, t = im.cam_from_world().rotation.matrix(), im.cam_from_world().translation
        pts = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in im.points2D if p.has_point3D()]
        if len(pts) < 20:
            continue
        xy = np.array([p[0] for p in pts])
        Xc = np.array([p[1] for p in pts]) @ R.T + t
        keep = Xc[:, 2] > 0.5
        xy, Xc = xy[keep], Xc[keep]
        u = np.clip((xy[:, 0] * w / im.camera.width).astype(int), 0, w - 1)
        v = np.clip((xy[:, 1] * h / im.camera.height).astype(int), 0, h - 1)
        y = np.zeros((3, h, w), np.float32)
        m = np.zeros((h, w), np.float32)
        # the nearest point wins a cell: a sign in front of a wall is the sign
        order = np.argsort(-Xc[:, 2])
        y[:, v[order], u[order]] = Xc[order].T
        m[v, u] = 1.0
        xs.append(cv2.resize(img, SEG_INPUT, interpolation=cv2.INTER_AREA))
        ys.append(y)
        ms.append(m)
        names.append(im.name)
    return np.stack(xs), np.stack(ys), np.stack(ms), names


def split(names, every=5):
    """Hold out every ``every``-th reference image (in video order) for evaluation."""
    idx = np.arange(len(names))
    test = idx % every == every - 1
    return idx[~test], idx[test]


def _loss(out, target):
    y, m = target
    z = y[:, 2].clamp(min=0.5)
    rel = (torch.log(out[:, 2].clamp(min=1e-3)) - torch.log(z)).abs() \
        + ((out[:, 0] - y[:, 0]).abs() + (out[:, 1] - y[:, 1]).abs()) / z
    return (rel * m).sum() / m.sum().clamp(min=1)


# The frozen stages' features of every training image are computed once, not in each epoch (they do not
# change while the rest trains; that pass was about a quarter of the training), when they fit in this many
# bytes: some 1,300 reference images. A longer drive computes them minibatch by minibatch.
FEATURE_CACHE_BYTES = 2 << 30


@torch.no_grad()
def frozen_features(net, x, max_bytes=FEATURE_CACHE_BYTES, batch=32):
    """(e1, e2, d3) of :meth:`SegNet.trunk_start` for uint8 images ``x``, channels-last float tensors; None
    when they would take more than ``max_bytes``."""
    was = net.training
    net.eval()
    try:
        parts = []
        for i in range(0, len(x), batch):
            parts.append(net.trunk_start(to_tensor(x[i:i + batch]).contiguous(memory_format=torch.channels_last)))
            if i == 0 and len(x) * sum(f[:1].nbytes for f in parts[0]) > max_bytes:
                return None
    finally:
        net.train(was)
    return tuple(torch.cat([p[k] for p in parts]).contiguous(memory_format=torch.channels_last) for k in range(3))


def train(store, epochs=20, batch=8, seed=0, progress=None, every=5):
    """Fine-tune the localizer on the store's geometric layer; returns (net, card) with the held-out evaluation."""

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    x, y, m, names = training_set(store)
    tr, te = split(names, every)
    if len(tr) < 10:
        raise BadInput(f"only {len(tr)} reference images to train on; reconstruct a longer drive first")
    net = LocNet()
    seg = SegNet()
    load_weights(seg, MODELS_DIR / "segmenter")
    state = {k: v for k, v in seg.state_dict().items() if not k.startswith("head.")}
    net.load_state_dict(state, strict=False)
    for name, p in net.named_parameters():
        if name.split(".")[0] in FROZEN:
            p.requires_grad_(False)
    for name in FROZEN:  # frozen BatchNorm statistics too
        getattr(net, name).eval()
    ym = np.concatenate([y, m[:, None]], 1)
    # channels-last weights and batches: the layout oneDNN runs these convolutions and their gradients fastest in
    net = net.to(memory_format=torch.channels_last)

    xs, ys = x[tr], ym[tr]
    feats = frozen_features(net, xs)
    if feats is not None:   # minibatches of indices into the features
        xs = np.arange(len(xs))

    def batch_fn(xb, yb):
        t = torch.from_numpy(yb)
        if feats is not None:
            i = torch.from_numpy(xb)
            return tuple(f[i].contiguous(memory_format=torch.channels_last) for f in feats), (t[:, :3], t[:, 3])
        return to_tensor(xb).contiguous(memory_format=torch.channels_last), (t[:, :3], t[:, 3])

    class _Frozen(torch.nn.Module):
        # fit_net puts the whole net in train mode each epoch; the frozen stages keep their statistics
        def __init__(self, net):
            super().__init__()
            self.net = net

        def train(self, mode=True):
            super().train(mode)
            for n in FROZEN:
                getattr(self.net, n).eval()
            return self

        def forward(self, x):
            if isinstance(x, tuple):   # the frozen stages' features
                return self.net.head_of(self.net.trunk_end(*x))
            return self.net(x)

    params_net = _Frozen(net)
    fit_net(params_net, xs, ys, Schedule(epochs, batch, 2e-3), rng, batch_fn, _loss, progress)
    net = net.to(memory_format=torch.contiguous_format).eval()
    table = evaluate(net, x[te], y[te], m[te])
    card = dict(model="LocNet", input_size=SEG_INPUT, output_size=OUT_SIZE, channels=["lateral", "height", "depth"],
                init="shipped segmenter (encoder and first decoder stage frozen)", frozen=list(FROZEN),
                training=dict(images=len(tr), held_out=len(te), epochs=epochs, batch=batch, seed=seed,
                              labels="SfM keypoints in camera frame", loss="masked log-depth + relative "
                                                                           "lateral/height L1"),
                evaluation=table)
    return net, card


@torch.no_grad()
def predict(net, frames_bgr):
    """(N, 3, h, w) lateral, height, depth in metres for frames of any size."""
    x = to_tensor([cv2.resize(f, SEG_INPUT, interpolation=cv2.INTER_AREA) for f in frames_bgr])
    return net(x.contiguous(memory_format=torch.channels_last)).contiguous().numpy()


@torch.no_grad()
def evaluate(net, x, y, m, ranges=RANGES):
    """The paper's table: absolute and relative error of depth, height and lateral by depth range."""
    out = np.concatenate([net(to_tensor(x[i:i + 16])).numpy() for i in range(0, len(x), 16)])
    sel = m > 0
    pred, true = out.transpose(0, 2, 3, 1)[sel], y.transpose(0, 2, 3, 1)[sel]
    rows = []
    for lo, hi in ranges:
        k = (true[:, 2] >= lo) & (true[:, 2] < hi)
        row = dict(range=f"{lo}-{hi} m", n=int(k.sum()))
        for c, name in ((2, "depth"), (1, "height"), (0, "lateral")):
            if k.any():
                err = np.abs(pred[k, c] - true[k, c])
                row[f"{name}_abs_m"] = float(np.mean(err))
                # relative to depth: a lateral offset near zero has no meaningful error of its own
                row[f"{name}_rel"] = float(np.mean(err / true[k, 2]))
        rows.append(row)
    return rows


def save(net, card):
    """safetensors bytes of the weights and the card as JSON text (stored in the store's store_models)."""
    from safetensors.torch import save

    return save({k: v.contiguous() for k, v in net.state_dict().items()}), json.dumps(card, default=float)


def load(store):
    """The store's trained localizer and its card; a clear error when there is none or it is corrupt."""
    from safetensors import SafetensorError
    from safetensors.torch import load as load_bytes

    rows = store.read("store_models", where="name = ?", args=("localizer",))
    if not len(rows):
        raise BadInput(f"{store.path.name} has no trained localizer; run mapstore train localizer {store.path.name}")
    r = rows.iloc[-1]
    try:
        state = load_bytes(bytes(r["weights"]))
        net = LocNet()
        net.load_state_dict(state, strict=True)
    except (SafetensorError, RuntimeError, ValueError) as e:
        raise BadInput(f"the stored localizer is not readable ({str(e)[:120]}); train it again") from None
    net.eval()
    return net, json.loads(r["card"])


MAX_EXPECTED_ERROR_M = 2.5


def distance_limit(card, max_error=MAX_EXPECTED_ERROR_M):
    """The range U's far end: the last range of the evaluation table whose mean depth error is under ``max_error``."""
    limit = 10.0
    for row in card.get("evaluation", []):
        hi = float(row["range"].split(" ")[0].split("-")[1])
        if row.get("depth_abs_m", float("inf")) <= max_error:
            limit = hi
        else:
            break
    return limit


def expected_error(card, distance):
    """Expected position error (m) at ``distance`` from the evaluation table (depth error dominates)."""
    for row in card.get("evaluation", []):
        lo, hi = (float(v) for v in row["range"].split(" ")[0].split("-"))
        if lo <= distance < hi and "depth_rel" in row:
            return float(math.hypot(row["depth_rel"], row.get("lateral_rel", 0.0), row.get("height_rel",
                                                                                           0.0)) * distance)
    return float("inf")


def box_offset(B, box, width, height, sign_prob=None):
    """The camera-frame offset of a box: the median over its sign pixels (its centre cells if none)."""
    h, w = B.shape[1:]
    x0, x1 = int(box[0] * w / width), int(np.ceil(box[2] * w / width))
    y0, y1 = int(box[1] * h / height), int(np.ceil(box[3] * h / height))
    x1, y1 = max(x1, x0 + 1), max(y1, y0 + 1)
    cells = B[:, y0:y1, x0:x1].reshape(3, -1)
    m = sign_prob[y0:y1, x0:x1].reshape(-1) > 0.5 if sign_prob is not None else np.zeros(cells.shape[1], bool)
    if m.sum() >= 1:
        cells = cells[:, m]
    else:  # the box's background would pull the depth far behind the sign: take its centre cell
        cy, cx = min(int((box[1] + box[3]) / 2 * h / height), h - 1), min(int((box[0] + box[2]) / 2 * w / width), w - 1)
        cells = B[:, cy:cy + 1, cx:cx + 1].reshape(3, -1)
    return np.median(cells, axis=1)
