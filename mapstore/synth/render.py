"""The renderer of the synthetic world: textured quads seen by a pinhole dashcam, with label maps.
"""

import math

import cv2
import numpy as np

from mapstore.synth.scene import KIND_CLASS
from mapstore.taxonomy import SEG_CLASSES


def look_rotation(yaw, pitch, roll=0.0):
    """World-to-camera rotation for a camera looking along heading ``yaw`` (radians from east, CCW).

    Camera axes: x right, y down, z forward. Positive pitch looks up.
    """
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    R = np.stack([right, down, fwd])  # rows: camera axes in world coordinates
    cp, sp = math.cos(pitch), math.sin(pitch)
    Rx = np.array([[1, 0, 0], [0, cp, sp], [0, -sp, cp]])  # pitch up about camera x
    cr, sr = math.cos(roll), math.sin(roll)
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return Rz @ Rx @ R


class Renderer:
    """Draws a scene from a camera pose with OpenCV warps, far to near."""

    def __init__(self, scene, K, width, height, max_dist=70.0):
        self.scene, self.K, self.w, self.h, self.max_dist = scene, K, width, height, max_dist
        self.Kinv = np.linalg.inv(K)
        self._ground_quarter = cv2.pyrDown(cv2.pyrDown(scene.ground))
        uu, vv = np.meshgrid(np.arange(width), np.arange(height))
        self._pix = np.stack([uu, vv, np.ones_like(uu)], -1).reshape(-1, 3).astype(np.float64)
        self.visible = {}   # sign_id -> the share of its plate in sight in the last render()

    def render(self, R, C, sky_top=(235, 200, 160), sky_bottom=(250, 235, 215), extra=(), labels=False):
        """The image (float32 BGR) seen from pose (R, C); with ``labels`` also its class map (uint8)."""
        img = np.empty((self.h, self.w, 3), np.float32)
        v = np.linspace(0, 1, self.h)[:, None, None]
        img[:] = np.array(sky_top) * (1 - v) + np.array(sky_bottom) * v
        self._lab = np.full((self.h, self.w), SEG_CLASSES.index("sky"), np.uint8) if labels else None
        # which quad is on top at each pixel, so a sign plate behind a facade, a tree or a truck is known
        # to be hidden: the truth boxes say how much of each plate is in sight (``self.visible``)
        self._owner = np.full((self.h, self.w), -1, np.int32)
        self._drawn = {}
        self._ground(img, R, C)
        quads = list(self.scene.quads) + list(extra)
        centres = np.array([q.centre for q in quads])
        d = np.linalg.norm(centres - C, axis=1)
        fwd = R[2]
        ahead = (centres - C) @ fwd
        diag = np.array([np.linalg.norm(q.ea) + np.linalg.norm(q.eb) for q in quads])
        keep = (d < self.max_dist + diag) & (ahead > -diag)
        for i in np.argsort(-d):
            if keep[i]:
                self._quad(img, quads[i], R, C, int(i))
        on_top = np.bincount(self._owner[self._owner >= 0].ravel(), minlength=len(quads))
        self.visible = {quads[i].sign_id: float(on_top[i]) / n for i, n in self._drawn.items()}
        return (img, self._lab) if labels else img

    def _ground(self, img, R, C):
        x0, y0, x1, y1 = self.scene.ground_bounds
        ppm = self.scene.ground_ppm
        # ground texel (u, v) -> world (x0 + u/ppm, y1 - v/ppm, 0) -> image
        A = np.array([1 / ppm, 0, 0])
        B = np.array([0, -1 / ppm, 0])
        O = np.array([x0, y1, 0.0])
        H = self.K @ np.column_stack([R @ A, R @ B, R @ (O - C)])
        # only pixels whose ray goes down and hits the ground within range
        rays = self._pix @ (R.T @ self.Kinv).T
        rz = rays[:, 2].reshape(self.h, self.w)
        with np.errstate(divide="ignore", invalid="ignore"):
            dist = np.where(rz < 0, C[2] / -rz * np.linalg.norm(rays[:, :2].reshape(self.h, self.w, 2), axis=-1),
                            np.inf)
        mask = dist < self.max_dist * 1.5
        # pick a coarser ground level for the far field to avoid aliasing
        g = self.scene.ground
        warped = cv2.warpPerspective(g, H, (self.w, self.h), flags=cv2.INTER_LINEAR | cv2.WARP_FILL_OUTLIERS,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=(60, 110, 60))
        # quarter-resolution ground for the far field (a texel of it is 4x4 of the full one)
        half = cv2.warpPerspective(self._ground_quarter, H @ np.diag([4, 4, 1.0]), (self.w, self.h),
                                   flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(60, 110, 60))
        far = dist > 25
        out = np.where(far[..., None], half, warped).astype(np.float32)
        img[mask] = out[mask]
        if self._lab is not None and self.scene.ground_labels is not None:
            lab = cv2.warpPerspective(self.scene.ground_labels, H, (self.w, self.h), flags=cv2.INTER_NEAREST,
                                      borderMode=cv2.BORDER_CONSTANT, borderValue=SEG_CLASSES.index("vegetation"))
            self._lab[mask] = lab[mask]

    def _quad(self, img, q, R, C, index=-1, near=0.3):
        P = np.array([q.p0, q.p0 + q.ea, q.p0 + q.ea + q.eb, q.p0 + q.eb])
        Xc = (P - C) @ R.T
        if (Xc[:, 2] < near).all():
            return
        poly = _clip_near(Xc, near)
        if len(poly) < 3:
            return
        uv = poly @ self.K.T
        uv = uv[:, :2] / uv[:, 2:3]
        x0, y0 = np.floor(uv.min(0)).astype(int)
        x1, y1 = np.ceil(uv.max(0)).astype(int)
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, self.w), min(y1, self.h)
        if x1 <= x0 or y1 <= y0:
            return
        pyr = self.scene.pyramids[q.tex]
        tex = pyr[0]
        th, tw = tex.shape[:2]
        u0 = getattr(q, "u0", 0.0)
        u1 = getattr(q, "u1", float(tw))
        # texture pixel (a, b) -> world p0 + ea*(a-u0)/(u1-u0) + eb*b/th
        A = q.ea / (u1 - u0)
        B = q.eb / th
        O = q.p0 - A * u0
        H = self.K @ np.column_stack([R @ A, R @ B, R @ (O - C)])
        # level of detail from the texel size at the quad's farthest corner
        px_per_texel = self.K[0, 0] * np.linalg.norm(A) / max(Xc[:, 2].max(), near)
        level = int(np.clip(math.floor(math.log2(max(1.0, 1.0 / max(px_per_texel, 1e-6)))), 0, len(pyr) - 1))
        if level:
            tex = pyr[level]
            s = 2 ** level
            H = H @ np.diag([s, s, 1.0])
        T = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]]) @ H
        warped = cv2.warpPerspective(tex, T, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillPoly(mask, [np.round((uv - [x0, y0]) * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
        a = (warped[..., 3].astype(np.float32) / 255.0) * (mask.astype(np.float32) / 255.0)
        roi = img[y0:y1, x0:x1]
        roi *= (1 - a[..., None])
        roi += warped[..., :3].astype(np.float32) * a[..., None]
        solid = a > 0.5
        if self._lab is not None:
            self._lab[y0:y1, x0:x1][solid] = KIND_CLASS.get(q.kind, 0)
        self._owner[y0:y1, x0:x1][solid] = index
        if getattr(q, "sign_id", None) is not None:
            self._drawn[index] = max(int(solid.sum()), 1)


def _clip_near(Xc, near):
    """Sutherland-Hodgman clip of a polygon (camera coordinates) to z >= near."""
    out = []
    n = len(Xc)
    for i in range(n):
        a, b = Xc[i], Xc[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out)


def sign_box(sign, R, C, K, width, height, lens=None):
    """The sign plate's bounding box in the image (x0, y0, x1, y1), or None when not in view; ``lens``
    (a :class:`mapstore.synth.lens.Lens`) projects through its distortion."""
    fx, fy = sign["facing"]
    vr = np.array([-fy, fx])
    c = np.array([sign["e"], sign["n"]])
    size = sign["size"]
    pts = []
    for dx in (-0.5, 0.5):
        for dz in (-0.5, 0.5):
            xy = c + vr * size * dx
            pts.append([xy[0], xy[1], sign["z"] + size * dz])
    Xc = (np.array(pts) - C) @ R.T
    if (Xc[:, 2] < 0.5).any():
        return None
    facing_cam = np.dot(np.array([fx, fy]), (C[:2] - c)) > 0
    if not facing_cam:
        return None
    if lens is not None:
        uv = lens.project(Xc)
    else:
        uv = Xc @ K.T
        uv = uv[:, :2] / uv[:, 2:3]
    x0, y0 = uv.min(0)
    x1, y1 = uv.max(0)
    if x1 < 0 or y1 < 0 or x0 >= width or y0 >= height:
        return None
    return [float(max(x0, 0)), float(max(y0, 0)), float(min(x1, width - 1)), float(min(y1, height - 1))]
