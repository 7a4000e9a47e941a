"""A synthetic street world with known truth: ``mapstore synth``.

The world is a street network (a straight stretch leading into a loop with
rounded corners) lined with textured facades, fences, trees, poles and traffic
signs of the paper's classes. Each day is one drive around it, rendered as a
dashcam video (perspective camera, painter's algorithm over textured planar
quads, the ground as one plane homography), with GPS tracks at 1 Hz as GPX and
NMEA that carry white noise and a slow bias drift. Day 2 differs from day 1 by
known sign changes. The layout of the output is fixed (see ``write_world``).

Conventions of the truth files: positions are WGS84 lon/lat with ellipsoidal
heights; quaternions (qw, qx, qy, qz) rotate camera-frame vectors (x right,
y down, z forward, as OpenCV and COLMAP) into the local east-north-up frame
whose origin is ``world.json``'s ``origin``.
"""

import csv
import datetime as dt
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import gpxpy.gpx
import numpy as np
import shapely
from pynmeagps import GET, NMEAMessage
from shapely.geometry import LineString, Point

from .errors import BadInput
from .geo import LocalFrame
from .signs import SIGN_CLASSES, SIGN_COLORS, draw_sign

ROAD_HALF_WIDTH = 3.5
LANE_OFFSET = 1.8  # the car drives this far right of the centreline
SIGN_OFFSET = 4.3
FACADE_OFFSET = 9.5
CHANGE_RADIUS = 20.0  # the paper's R; a moved sign moves further than this

# semantic classes of the rendered label maps (and of the segmenter)
SEG_CLASSES = ["other", "road", "sky", "building", "vegetation", "pole", "traffic-sign", "vehicle"]
_KIND_CLASS = {"facade": 3, "fence": 0, "tree": 4, "pole": 5, "sign": 6, "signback": 0, "vehicle": 7}


# --- the street network ------------------------------------------------------------

def route_polyline(length_m, corner_r=12.0, step=0.5):
    """The drive's centreline: a straight stretch north, then a clockwise loop and a short overlap.

    Returns (points Nx2, arclength N). The loop's size scales with ``length_m``.
    """
    k = max(length_m, 60.0) / 300.0
    S, W, H = 60.0 * k, 70.0 * k, 50.0 * k
    r = min(corner_r, 0.3 * min(W, H))
    corners = [(0.0, H), (W, H), (W, 0.0), (0.0, 0.0)]
    pts = [(0.0, -S)]
    # clockwise loop with rounded corners, then on north again past the junction
    seq = [(0.0, 0.0)] + corners + [(0.0, min(0.4 * H, 25.0 * k + 5))]
    line = []
    for i in range(1, len(seq) - 1):
        p0, p1, p2 = map(np.array, (seq[i - 1], seq[i], seq[i + 1]))
        d0 = (p1 - p0) / np.linalg.norm(p1 - p0)
        d1 = (p2 - p1) / np.linalg.norm(p2 - p1)
        a, b = p1 - d0 * r, p1 + d1 * r
        line.append(tuple(a))
        # arc from a to b, centre to the right of d0 (clockwise turn)
        centre = a + np.array([d0[1], -d0[0]]) * r
        a0 = math.atan2(a[1] - centre[1], a[0] - centre[0])
        a1 = math.atan2(b[1] - centre[1], b[0] - centre[0])
        if a1 > a0:
            a1 -= 2 * math.pi
        for t in np.linspace(0, 1, 12)[1:-1]:
            ang = a0 + (a1 - a0) * t
            line.append((centre[0] + r * math.cos(ang), centre[1] + r * math.sin(ang)))
        line.append(tuple(b))
    pts = pts + line + [seq[-1]]
    ls = LineString(pts)
    s = np.arange(0, ls.length, step)
    xy = np.array([ls.interpolate(v).coords[0] for v in s])
    return xy, s


def _tangent(xy):
    d = np.gradient(xy, axis=0)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


# --- textures ------------------------------------------------------------------------

def _noise(rng, h, w, scales=(4, 16, 64), amps=(0.5, 0.3, 0.2)):
    out = np.zeros((h, w), np.float32)
    for sc, a in zip(scales, amps):
        small = rng.random((max(2, h // sc), max(2, w // sc))).astype(np.float32)
        out += a * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    return out


def facade_texture(rng, width_m, height_m, ppm=24):
    """A building face: wall colour with noise, a window grid, a door and a shop sign band."""
    w, h = max(8, int(width_m * ppm)), max(8, int(height_m * ppm))
    base = np.array(rng.choice([(180, 190, 200), (120, 140, 170), (200, 200, 190), (90, 100, 140),
                                (160, 120, 100), (210, 170, 140), (140, 160, 150)]), np.float32)
    n = _noise(rng, h, w)[..., None]
    img = base * (0.65 + 0.7 * n) + rng.normal(0, 10, (h, w, 1)).astype(np.float32)
    # bricks or panels
    if rng.random() < 0.5:
        bh = int(ppm * 0.25)
        for y in range(0, h, bh):
            img[y:y + 1] *= 0.7
            off = (y // bh % 2) * ppm // 4
            for x in range(off, w, ppm // 2):
                img[y:y + bh, x:x + 1] *= 0.75
    floor_h = ppm * rng.uniform(2.8, 3.4)
    win_w = ppm * rng.uniform(0.8, 1.4)
    spacing = ppm * rng.uniform(2.0, 3.2)
    for fy in np.arange(floor_h * 0.9, h - floor_h * 0.5, floor_h):
        for fx in np.arange(spacing * 0.4, w - win_w, spacing):
            y0, y1 = int(h - fy - floor_h * 0.6), int(h - fy)
            x0, x1 = int(fx), int(fx + win_w)
            if y0 < 0:
                continue
            glass = np.array(rng.choice([(90, 70, 50), (120, 100, 80), (60, 60, 60), (150, 140, 120)]), np.float32)
            img[y0:y1, x0:x1] = glass + rng.normal(0, 12, (y1 - y0, x1 - x0, 3))
            cv2.rectangle(img, (x0, y0), (x1, y1), (230, 230, 230), max(1, ppm // 12))
            cv2.line(img, ((x0 + x1) // 2, y0), ((x0 + x1) // 2, y1), (230, 230, 230), 1)
    # ground floor: a door and a shop band with letters
    img = np.clip(img, 0, 255).astype(np.uint8)
    dx = int(rng.uniform(0.1, 0.8) * w)
    cv2.rectangle(img, (dx, h - int(2.2 * ppm)), (dx + int(1.1 * ppm), h), (40, 50, 70), -1)
    if rng.random() < 0.7 and w > 3 * ppm:
        by = h - int(3.0 * ppm)
        col = tuple(float(c) for c in rng.integers(0, 255, 3))
        cv2.rectangle(img, (0, by), (w, by + int(0.6 * ppm)), col, -1)
        letters = "".join(rng.choice(list("ABCDEFGHKMNPRSTUVWXYZ0123456789"), int(w / ppm / 1.2)))
        cv2.putText(img, letters, (int(0.2 * ppm), by + int(0.5 * ppm)), cv2.FONT_HERSHEY_SIMPLEX,
                    ppm / 55, (255 - col[0], 255 - col[1], 255 - col[2]), max(1, ppm // 14), cv2.LINE_AA)
    return np.dstack([img, np.full((h, w), 255, np.uint8)])


def tree_texture(rng, ppm=24, width_m=4.0, height_m=6.0):
    w, h = int(width_m * ppm), int(height_m * ppm)
    img = np.zeros((h, w, 3), np.float32)
    alpha = np.zeros((h, w), np.uint8)
    trunk_w = max(2, int(0.3 * ppm))
    cv2.rectangle(img, (w // 2 - trunk_w // 2, int(h * 0.55)), (w // 2 + trunk_w // 2, h), (40, 60, 80), -1)
    cv2.rectangle(alpha, (w // 2 - trunk_w // 2, int(h * 0.55)), (w // 2 + trunk_w // 2, h), 255, -1)
    for _ in range(60):
        cx, cy = rng.normal(w / 2, w / 6), rng.normal(h * 0.35, h / 8)
        r = rng.uniform(0.08, 0.2) * w
        cv2.circle(alpha, (int(cx), int(cy)), int(r), 255, -1)
    leaf = _noise(rng, h, w, scales=(2, 6, 20), amps=(0.5, 0.3, 0.2))
    green = np.stack([40 + 40 * leaf, 90 + 110 * leaf, 40 + 60 * leaf], -1)
    m = (alpha > 0) & (img.sum(-1) == 0)
    img[m] = green[m]
    return np.dstack([np.clip(img, 0, 255).astype(np.uint8), alpha])


def fence_texture(rng, width_m, ppm=24, height_m=1.2):
    w, h = max(4, int(width_m * ppm)), int(height_m * ppm)
    img = np.zeros((h, w, 3), np.uint8)
    alpha = np.zeros((h, w), np.uint8)
    col = tuple(int(c) for c in rng.choice([(60, 90, 120), (200, 200, 200), (40, 40, 40), (90, 130, 170)]))
    step = max(3, int(ppm * rng.uniform(0.12, 0.25)))
    for x in range(0, w, step):
        cv2.rectangle(img, (x, 0), (x + max(1, step // 2), h), col, -1)
        cv2.rectangle(alpha, (x, 0), (x + max(1, step // 2), h), 255, -1)
    for y in (int(0.15 * h), int(0.8 * h)):
        cv2.rectangle(img, (0, y), (w, y + max(2, h // 12)), col, -1)
        cv2.rectangle(alpha, (0, y), (w, y + max(2, h // 12)), 255, -1)
    noise = rng.normal(0, 15, img.shape)
    img = np.clip(img + noise, 0, 255).astype(np.uint8)
    return np.dstack([img, alpha])


def solid_texture(color, w=8, h=64):
    img = np.zeros((h, w, 4), np.uint8)
    img[..., :3] = color
    img[..., 3] = 255
    for x in range(w):
        img[:, x, :3] = np.clip(np.array(color) * (0.75 + 0.5 * x / w), 0, 255)
    return img


def ground_texture(rng, xy, bounds, ppm):
    """Top-down orthophoto of the ground (asphalt roads with markings, pavements, grass) and its labels."""
    x0, y0, x1, y1 = bounds
    w, h = int((x1 - x0) * ppm), int((y1 - y0) * ppm)

    def px(p):
        return np.stack([(p[:, 0] - x0) * ppm, (y1 - p[:, 1]) * ppm], -1).astype(np.int32)

    n = _noise(rng, h, w, scales=(3, 12, 48), amps=(0.5, 0.3, 0.2))
    grass = np.stack([40 + 50 * n, 100 + 90 * n, 50 + 60 * n], -1)
    img = grass.astype(np.float32)
    line = px(xy)
    pave = np.zeros((h, w), np.uint8)
    cv2.polylines(pave, [line], False, 255, int(2 * (ROAD_HALF_WIDTH + 2.5) * ppm))
    road = np.zeros((h, w), np.uint8)
    cv2.polylines(road, [line], False, 255, int(2 * ROAD_HALF_WIDTH * ppm))
    tiles = (150 + 60 * n)[..., None] * np.ones(3)
    grid = ((np.arange(w)[None, :] % int(0.5 * ppm) == 0) | (np.arange(h)[:, None] % int(0.5 * ppm) == 0))
    tiles[grid] *= 0.6
    img[pave > 0] = tiles[pave > 0]
    asphalt = (55 + 70 * n)[..., None] * np.ones(3) + rng.normal(0, 12, (h, w, 1))
    img[road > 0] = asphalt[road > 0]
    # dashed centre line and edge lines
    marks = np.zeros((h, w), np.uint8)
    dash = int(3 / 0.5)
    for i in range(0, len(line) - dash, dash * 2):
        cv2.polylines(marks, [line[i:i + dash]], False, 255, max(1, int(0.15 * ppm)))
    t = _tangent(xy)
    nrm = np.stack([t[:, 1], -t[:, 0]], -1)
    for side in (-1, 1):
        cv2.polylines(marks, [px(xy + side * nrm * (ROAD_HALF_WIDTH - 0.3))], False, 255, max(1, int(0.12 * ppm)))
    img[marks > 0] = (225, 225, 225)
    # patches and manhole covers give the road surface texture to match
    for _ in range(int(len(xy) * 0.6)):
        i = rng.integers(0, len(xy))
        c = xy[i] + nrm[i] * rng.uniform(-ROAD_HALF_WIDTH, ROAD_HALF_WIDTH)
        p = px(c[None])[0]
        if rng.random() < 0.3:
            cv2.circle(img, tuple(int(v) for v in p), int(0.35 * ppm), (35, 35, 40), -1)
        else:
            ax = (int(rng.uniform(0.2, 0.8) * ppm), int(rng.uniform(0.1, 0.5) * ppm))
            shade = float(rng.uniform(30, 110))
            cv2.ellipse(img, tuple(int(v) for v in p), ax, float(rng.uniform(0, 180)), 0, 360, (shade,) * 3, -1)
    labels = np.full((h, w), SEG_CLASSES.index("vegetation"), np.uint8)
    labels[pave > 0] = SEG_CLASSES.index("other")
    labels[road > 0] = SEG_CLASSES.index("road")
    return np.clip(img, 0, 255).astype(np.uint8), labels


# --- scene objects ---------------------------------------------------------------------

@dataclass
class Quad:
    """A planar textured rectangle: corner p0, edge vectors ea (texture x) and eb (texture y)."""

    p0: np.ndarray
    ea: np.ndarray
    eb: np.ndarray
    tex: int  # index into the scene's texture list
    kind: str = "facade"

    @property
    def centre(self):
        return self.p0 + 0.5 * self.ea + 0.5 * self.eb


def vertical_quad(a, b, z0, z1, tex, kind):
    """A vertical rectangle from ground point a to b (texture left to right), z0..z1 high (texture top is z1)."""
    a3 = np.array([a[0], a[1], z1])
    ea = np.array([b[0] - a[0], b[1] - a[1], 0.0])
    eb = np.array([0.0, 0.0, z0 - z1])
    return Quad(a3, ea, eb, tex, kind)


@dataclass
class Scene:
    textures: list = field(default_factory=list)
    pyramids: list = field(default_factory=list)
    quads: list = field(default_factory=list)
    ground: np.ndarray | None = None
    ground_labels: np.ndarray | None = None
    ground_bounds: tuple = (0, 0, 0, 0)
    ground_ppm: float = 10.0

    def add_texture(self, tex):
        self.textures.append(tex)
        pyr = [tex]
        while min(pyr[-1].shape[:2]) > 8:
            pyr.append(cv2.pyrDown(pyr[-1]))
        self.pyramids.append(pyr)
        return len(self.textures) - 1


def build_static_scene(rng, xy, s):
    """Facades, fences, trees and poles along both sides of the route (everything but signs)."""
    scene = Scene()
    route = LineString(xy)
    t = _tangent(xy)
    nrm = np.stack([t[:, 1], -t[:, 0]], -1)  # to the right of travel
    pole_tex = scene.add_texture(solid_texture((150, 150, 150)))
    for side in (1, -1):
        off = xy + side * nrm * FACADE_OFFSET
        # keep only facade points well away from every road (junctions, the other side of the loop)
        dist = shapely.distance(shapely.points(off), route)
        ok = dist > FACADE_OFFSET - 0.6
        i = 0
        n = len(off)
        while i < n - 4:
            if not ok[i]:
                i += 1
                continue
            kind = rng.choice(["building", "building", "building", "fence", "trees"])
            length = rng.uniform(6, 16) if kind == "building" else rng.uniform(4, 10)
            j = i
            while j < n - 1 and ok[j + 1] and s[j + 1] - s[i] < length:
                j += 1
            if s[j] - s[i] < 2.0:
                i = j + 1
                continue
            seg = off[i:j + 1]
            if kind == "building":
                height = rng.uniform(5, 14)
                setback = rng.uniform(0, 1.5)
                seg = seg + side * nrm[i:j + 1] * setback
                tex = scene.add_texture(facade_texture(rng, s[j] - s[i], height))
                _strip(scene, seg, 0.0, height, tex, "facade", flip=(side == 1))
            elif kind == "fence":
                tex = scene.add_texture(fence_texture(rng, s[j] - s[i]))
                seg = seg - side * nrm[i:j + 1] * rng.uniform(0.5, 2.5)
                _strip(scene, seg, 0.0, 1.2, tex, "fence", flip=(side == 1))
            else:
                for k in range(i, j, 8):
                    c = off[k] - side * nrm[k] * rng.uniform(1.0, 3.0)
                    tex = scene.add_texture(tree_texture(rng))
                    hgt = rng.uniform(4.5, 7.5)
                    for ang in (0.0, math.pi / 2):
                        d = np.array([math.cos(ang + 0.3 * k), math.sin(ang + 0.3 * k)]) * 2.0
                        scene.quads.append(vertical_quad(c - d, c + d, 0.0, hgt, tex, "tree"))
            i = j + 2 + int(rng.integers(0, 6))
        # street lamps / poles between the pavement and the buildings
        for k in range(int(rng.integers(0, 20)), n, int(rng.integers(40, 70))):
            c = xy[k] + side * nrm[k] * (ROAD_HALF_WIDTH + 1.8)
            if shapely.distance(Point(c), route) < ROAD_HALF_WIDTH + 1.0:
                continue
            scene.quads += pole_quads(c, 5.5, 0.12, pole_tex)
    return scene


def car_texture(rng):
    """A car's side: body colour, a window band and two dark wheels."""
    w, h = 96, 36
    body = np.array(rng.choice([(30, 30, 160), (160, 160, 160), (40, 40, 40), (180, 120, 40), (220, 220, 220)]), np.uint8)
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = body
    img[4:16, 14:82] = (70, 60, 50)
    cv2.line(img, (48, 4), (48, 16), tuple(int(c) for c in body), 2)
    for x in (22, 74):
        cv2.circle(img, (x, 32), 8, (20, 20, 20), -1)
    img = np.clip(img.astype(np.float32) + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8)
    return np.dstack([img, np.full((h, w), 255, np.uint8)])


def car_quads(scene, rng, c, d):
    """A parked car: a 4.2 x 1.8 x 1.5 m box along direction d centred at ground point c."""
    d = d / np.linalg.norm(d)
    n = np.array([d[1], -d[0]])
    L, W, H = 4.2, 1.8, 1.5
    side = scene.add_texture(car_texture(rng))
    roof = scene.add_texture(solid_texture((90, 90, 90), 16, 16))
    a, b = c - d * L / 2, c + d * L / 2
    quads = [vertical_quad(a + n * W / 2, b + n * W / 2, 0.0, H, side, "vehicle"),
             vertical_quad(b - n * W / 2, a - n * W / 2, 0.0, H, side, "vehicle"),
             vertical_quad(b + n * W / 2, b - n * W / 2, 0.0, H, roof, "vehicle"),
             vertical_quad(a - n * W / 2, a + n * W / 2, 0.0, H, roof, "vehicle")]
    p0 = np.array([*(a + n * W / 2), H])
    quads.append(Quad(p0, np.array([*(d * L), 0.0]), np.array([*(-n * W), 0.0]), roof, "vehicle"))
    return quads


def _strip(scene, seg, z0, z1, tex, kind, flip):
    """Quads along a polyline sharing one texture, merged where the polyline is straight."""
    if flip:
        seg = seg[::-1]
    lengths = np.r_[0, np.cumsum(np.linalg.norm(np.diff(seg, axis=0), axis=1))]
    total = lengths[-1]
    if total <= 0:
        return
    tex_w = scene.textures[tex].shape[1]
    # break the polyline where its direction turns
    d = np.diff(seg, axis=0)
    ang = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    breaks = [0]
    for k in range(1, len(d)):
        if abs(ang[k] - ang[breaks[-1]]) > math.radians(4) or lengths[k] - lengths[breaks[-1]] > 12:
            breaks.append(k)
    breaks.append(len(seg) - 1)
    for a, b in zip(breaks[:-1], breaks[1:]):
        if b <= a:
            continue
        q = vertical_quad(seg[a], seg[b], z0, z1, tex, kind)
        q.u0, q.u1 = lengths[a] / total * tex_w, lengths[b] / total * tex_w
        scene.quads.append(q)


def pole_quads(c, height, radius, tex):
    """Two crossed quads: a pole seen from any side."""
    out = []
    for ang in (0.0, math.pi / 2):
        d = np.array([math.cos(ang), math.sin(ang)]) * radius
        out.append(vertical_quad(c - d, c + d, 0.0, height, tex, "pole"))
    return out


def sign_quads(scene, sign, tex_cache, back_tex):
    """The plate (front and back) and the pole of one sign, facing the traffic that passes it."""
    e, n, z = sign["e"], sign["n"], sign["z"]
    fx, fy = sign["facing"]  # unit vector the sign's face looks along (towards oncoming cars)
    size = sign["size"]
    c = np.array([e, n])
    vr = np.array([-fy, fx])  # the right of a viewer in front of the sign, looking along -facing
    a, b = c - vr * size / 2 + np.array([fx, fy]) * 0.03, c + vr * size / 2 + np.array([fx, fy]) * 0.03
    cls = sign["sign_class"]
    if cls not in tex_cache:
        tex_cache[cls] = scene.add_texture(draw_sign(cls, 128))
    front = vertical_quad(a, b, z - size / 2, z + size / 2, tex_cache[cls], "sign")
    front.sign_id = sign["id"]
    back = vertical_quad(b - np.array([fx, fy]) * 0.05, a - np.array([fx, fy]) * 0.05, z - size / 2, z + size / 2,
                         back_tex, "signback")
    return [front, back]


# --- rendering -----------------------------------------------------------------------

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

    def render(self, R, C, sky_top=(235, 200, 160), sky_bottom=(250, 235, 215), extra=(), labels=False):
        """The image (float32 BGR) seen from pose (R, C); with ``labels`` also its class map (uint8)."""
        img = np.empty((self.h, self.w, 3), np.float32)
        v = np.linspace(0, 1, self.h)[:, None, None]
        img[:] = np.array(sky_top) * (1 - v) + np.array(sky_bottom) * v
        self._lab = np.full((self.h, self.w), SEG_CLASSES.index("sky"), np.uint8) if labels else None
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
                self._quad(img, quads[i], R, C)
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
            dist = np.where(rz < 0, C[2] / -rz * np.linalg.norm(rays[:, :2].reshape(self.h, self.w, 2), axis=-1), np.inf)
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

    def _quad(self, img, q, R, C, near=0.3):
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
        if self._lab is not None:
            self._lab[y0:y1, x0:x1][a > 0.5] = _KIND_CLASS.get(q.kind, 0)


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


def sign_box(sign, R, C, K, width, height):
    """The sign plate's bounding box in the image (x0, y0, x1, y1), or None when not in view."""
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
    uv = Xc @ K.T
    uv = uv[:, :2] / uv[:, 2:3]
    x0, y0 = uv.min(0)
    x1, y1 = uv.max(0)
    if x1 < 0 or y1 < 0 or x0 >= width or y0 >= height:
        return None
    return [float(max(x0, 0)), float(max(y0, 0)), float(min(x1, width - 1)), float(min(y1, height - 1))]


# --- signs and their changes ---------------------------------------------------------------

def place_signs(rng, xy, s, n_signs):
    """Signs on the right of travel, away from corners and the junction; one same-class pair close together."""
    t = _tangent(xy)
    nrm = np.stack([t[:, 1], -t[:, 0]], -1)
    curv = np.abs(np.gradient(np.unwrap(np.arctan2(t[:, 1], t[:, 0]))))
    straight = np.convolve(curv < 1e-3, np.ones(21), mode="same") >= 21
    route = LineString(xy)
    usable = [k for k in range(len(xy)) if straight[k] and 8 < s[k] < s[-1] - 25]
    chosen = []
    for k in rng.permutation(usable):
        pos = xy[k] + nrm[k] * SIGN_OFFSET
        if shapely.distance(Point(pos), route) < SIGN_OFFSET - 0.3:
            continue  # too near another road (the overlap or the junction)
        if all(np.linalg.norm(pos - np.array([c["e"], c["n"]])) > 10 for c in chosen):
            chosen.append(dict(e=float(pos[0]), n=float(pos[1]), k=int(k), facing=(float(-t[k][0]), float(-t[k][1]))))
        if len(chosen) >= n_signs:
            break
    classes = list(rng.permutation(SIGN_CLASSES))
    for i, c in enumerate(chosen):
        c["sign_class"] = classes[i % len(classes)]
    # the paper's hard case: two signs of one type a few metres apart
    if chosen:
        c0 = chosen[0]
        k = c0["k"]
        k2 = min(len(xy) - 1, k + int(3.5 / (s[1] - s[0])))
        pos = xy[k2] + nrm[k2] * SIGN_OFFSET
        chosen.append(dict(e=float(pos[0]), n=float(pos[1]), k=int(k2), facing=c0["facing"],
                           sign_class=c0["sign_class"]))
    for i, c in enumerate(chosen):
        c["id"] = i + 1
        c["z"] = float(rng.uniform(2.0, 2.6))
        c["size"] = float(rng.uniform(0.65, 0.8))
    return chosen


def make_changes(rng, signs, xy, s):
    """Day 2's signs from day 1's: two removed, two added, one replaced, one moved; the rest unchanged."""
    day2 = [dict(c) for c in signs]
    pair_ids = {signs[0]["id"], signs[-1]["id"]} if signs else set()
    candidates = [c["id"] for c in signs if c["id"] not in pair_ids]
    pick = list(rng.permutation(candidates))
    changes = []
    removed = pick[:2]
    replaced = pick[2:3]
    moved = pick[3:4]
    by_id = {c["id"]: c for c in day2}
    for sid in removed:
        c = by_id.pop(sid)
        changes.append(dict(change_type="removed", sign_class=c["sign_class"], e=c["e"], n=c["n"], z=c["z"]))
    for sid in replaced:
        c = by_id[sid]
        new = next(x for x in rng.permutation(SIGN_CLASSES) if x != c["sign_class"])
        changes.append(dict(change_type="replaced", sign_class=new, old_class=c["sign_class"], e=c["e"], n=c["n"], z=c["z"]))
        c["sign_class"] = new
    t = _tangent(xy)
    nrm = np.stack([t[:, 1], -t[:, 0]], -1)
    route = LineString(xy)

    turn = np.abs(np.gradient(np.unwrap(np.arctan2(t[:, 1], t[:, 0]))))
    straight = np.convolve(turn < 1e-3, np.ones(21), mode="same") >= 21

    def free_spot(min_from, exclude_xy=(), spread=CHANGE_RADIUS * 1.25):
        """A straight roadside spot at least ``min_from`` from every sign and ``spread`` from other changes."""
        for k in rng.permutation(len(xy)):
            if not (10 < s[k] < s[-1] - 25) or not straight[k]:
                continue
            pos = xy[k] + nrm[k] * SIGN_OFFSET
            if shapely.distance(Point(pos), route) < SIGN_OFFSET - 0.3:
                continue
            if all(np.hypot(pos[0] - c["e"], pos[1] - c["n"]) > min_from for c in by_id.values()) and \
                    all(np.hypot(pos[0] - q[0], pos[1] - q[1]) > spread for q in exclude_xy):
                return k, pos
        return None, None

    next_id = max(c["id"] for c in signs) + 1 if signs else 1
    for sid in moved:
        c = by_id[sid]
        k, pos = free_spot(6, exclude_xy=[(c["e"], c["n"])] + [(ch["e"], ch["n"]) for ch in changes],
                           spread=CHANGE_RADIUS + 2)
        if k is None:
            continue
        changes.append(dict(change_type="moved", sign_class=c["sign_class"], e=float(pos[0]), n=float(pos[1]), z=c["z"],
                            from_e=c["e"], from_n=c["n"]))
        c.update(e=float(pos[0]), n=float(pos[1]), k=int(k), facing=(float(-t[k][0]), float(-t[k][1])))
    for _ in range(2):
        spots = [(ch["e"], ch["n"]) for ch in changes] + [(ch["from_e"], ch["from_n"]) for ch in changes if "from_e" in ch]
        k, pos = free_spot(6, exclude_xy=spots, spread=CHANGE_RADIUS + 2)
        if k is None:
            continue
        cls = str(rng.choice(SIGN_CLASSES))
        c = dict(id=next_id, e=float(pos[0]), n=float(pos[1]), k=int(k), facing=(float(-t[k][0]), float(-t[k][1])),
                 sign_class=cls, z=float(rng.uniform(2.0, 2.6)), size=float(rng.uniform(0.65, 0.8)))
        next_id += 1
        by_id[c["id"]] = c
        changes.append(dict(change_type="added", sign_class=cls, e=c["e"], n=c["n"], z=c["z"]))
    return sorted(by_id.values(), key=lambda c: c["id"]), changes


# --- drives -----------------------------------------------------------------------------

@dataclass
class DayConfig:
    day: int
    start: dt.datetime
    focal: float
    pitch_deg: float
    yaw_deg: float
    cam_height: float
    brightness: float
    tint: tuple
    speed: float
    phase: float


def day_configs(rng, days, width):
    base = dt.datetime(2026, 5, 4, 8, 0, 0, tzinfo=dt.timezone.utc)
    out = []
    for d in range(1, days + 1):
        out.append(DayConfig(
            day=d,
            start=base + dt.timedelta(days=d - 1, hours=int(rng.integers(0, 6)), minutes=int(rng.integers(0, 50))),
            focal=float(width * rng.uniform(0.62, 0.78)),
            pitch_deg=float(rng.uniform(-3.0, 0.0)),
            yaw_deg=float(rng.uniform(-1.5, 1.5)),
            cam_height=float(rng.uniform(1.35, 1.55)),
            brightness=float(rng.uniform(0.8, 1.15)),
            tint=tuple(float(v) for v in rng.uniform(0.92, 1.08, 3)),
            speed=float(rng.uniform(6.0, 8.0)),
            phase=float(rng.uniform(0, 2 * math.pi)),
        ))
    return out


def drive_poses(xy, s, cfg, fps):
    """True camera poses along the route: (times s, centres Nx3 local, R world-to-camera Nx3x3, yaw)."""
    ls_total = s[-1]
    n = int(ls_total / cfg.speed * fps)
    # speed varies gently; arclength of each frame
    tt = np.arange(n) / fps
    speed = cfg.speed * (1 + 0.15 * np.sin(2 * math.pi * tt / 23.0 + cfg.phase))
    arc = np.concatenate([[0.0], np.cumsum(speed[:-1] / fps)])
    arc = arc[arc < ls_total - 1.0]
    tt = tt[: len(arc)]
    px = np.interp(arc, s, xy[:, 0])
    py = np.interp(arc, s, xy[:, 1])
    t = _tangent(xy)
    tx, ty = np.interp(arc, s, t[:, 0]), np.interp(arc, s, t[:, 1])
    nx, ny = ty, -tx
    wander = LANE_OFFSET + 0.25 * np.sin(2 * math.pi * arc / 37.0 + cfg.phase)
    cx, cy = px + nx * wander, py + ny * wander
    # heading follows the driven path
    dx, dy = np.gradient(cx), np.gradient(cy)
    yaw = np.arctan2(dy, dx)
    yaw = np.unwrap(yaw)
    C = np.stack([cx, cy, np.full_like(cx, cfg.cam_height) + 0.02 * np.sin(tt * 3.1)], -1)
    Rs = np.array([look_rotation(y + math.radians(cfg.yaw_deg), math.radians(cfg.pitch_deg) + 0.004 * math.sin(a * 0.7))
                   for y, a in zip(yaw, arc)])
    return tt, C, Rs, yaw


def gps_track(rng, times, C, frame, start, noise_m=1.5, bias_m=1.5):
    """1 Hz GPS fixes with white noise and a slow bias drift, covering the whole drive."""
    t_end = times[-1]
    ts = np.arange(-2.0, t_end + 3.0, 1.0)
    ex = np.interp(ts, times, C[:, 0])
    ny = np.interp(ts, times, C[:, 1])
    phase = rng.uniform(0, 2 * math.pi, 4)
    period = rng.uniform(60, 200, 2)
    bias_e = bias_m * np.sin(2 * math.pi * ts / period[0] + phase[0])
    bias_n = bias_m * np.cos(2 * math.pi * ts / period[1] + phase[1])
    e = ex + bias_e + rng.normal(0, noise_m / math.sqrt(2), len(ts))
    n = ny + bias_n + rng.normal(0, noise_m / math.sqrt(2), len(ts))
    u = np.full(len(ts), 0.0) + 1.2 + 1.5 * np.sin(2 * math.pi * ts / 150 + phase[2]) + rng.normal(0, 2.0, len(ts))
    lon, lat, h = frame.to_wgs84(e, n, u)
    de, dn = np.gradient(ex), np.gradient(ny)
    speed = np.hypot(de, dn)
    course = np.degrees(np.arctan2(de, dn)) % 360
    when = [start + dt.timedelta(seconds=float(x)) for x in ts]
    return dict(time=when, lon=lon, lat=lat, h=h, speed=speed, course=course)


def write_gpx(track, path):
    gpx = gpxpy.gpx.GPX()
    gpx.creator = "mapstore synth"
    trk = gpxpy.gpx.GPXTrack(name="drive")
    seg = gpxpy.gpx.GPXTrackSegment()
    for t, lon, lat, h in zip(track["time"], track["lon"], track["lat"], track["h"]):
        seg.points.append(gpxpy.gpx.GPXTrackPoint(latitude=round(float(lat), 8), longitude=round(float(lon), 8),
                                                  elevation=round(float(h), 2), time=t))
    trk.segments.append(seg)
    gpx.tracks.append(trk)
    Path(path).write_text(gpx.to_xml(version="1.1"), encoding="utf-8")


def write_nmea(track, path, geoid_sep=40.0):
    lines = []
    for t, lon, lat, h, spd, cog in zip(track["time"], track["lon"], track["lat"], track["h"],
                                          track["speed"], track["course"]):
        tm = t.time().replace(tzinfo=None)
        common = dict(lat=float(lat), NS="N" if lat >= 0 else "S", lon=float(lon), EW="E" if lon >= 0 else "W")
        rmc = NMEAMessage("GP", "RMC", GET, time=tm, date=t.date(), status="A", spd=round(float(spd) * 1.943844, 2),
                          cog=round(float(cog), 1), posMode="A", **common)
        gga = NMEAMessage("GP", "GGA", GET, time=tm, quality=1, numSV=9, HDOP=0.9, alt=round(float(h) - geoid_sep, 2),
                          altUnit="M", sep=geoid_sep, sepUnit="M", **common)
        lines += [rmc.serialize(), gga.serialize()]
    Path(path).write_bytes(b"".join(lines))


def _quat_from_matrix(M):
    """(w, x, y, z) of a rotation matrix (Shepperd's method)."""
    tr = np.trace(M)
    if tr > 0:
        S = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * S, (M[2, 1] - M[1, 2]) / S, (M[0, 2] - M[2, 0]) / S, (M[1, 0] - M[0, 1]) / S
    elif M[0, 0] > M[1, 1] and M[0, 0] > M[2, 2]:
        S = math.sqrt(1.0 + M[0, 0] - M[1, 1] - M[2, 2]) * 2
        w, x, y, z = (M[2, 1] - M[1, 2]) / S, 0.25 * S, (M[0, 1] + M[1, 0]) / S, (M[0, 2] + M[2, 0]) / S
    elif M[1, 1] > M[2, 2]:
        S = math.sqrt(1.0 + M[1, 1] - M[0, 0] - M[2, 2]) * 2
        w, x, y, z = (M[0, 2] - M[2, 0]) / S, (M[0, 1] + M[1, 0]) / S, 0.25 * S, (M[1, 2] + M[2, 1]) / S
    else:
        S = math.sqrt(1.0 + M[2, 2] - M[0, 0] - M[1, 1]) * 2
        w, x, y, z = (M[1, 0] - M[0, 1]) / S, (M[0, 2] + M[2, 0]) / S, (M[1, 2] + M[2, 1]) / S, 0.25 * S
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def _signs_geojson(signs, frame):
    feats = []
    for c in signs:
        lon, lat, h = frame.to_wgs84(c["e"], c["n"], c["z"])
        feats.append({"type": "Feature", "id": c["id"],
                      "geometry": {"type": "Point", "coordinates": [float(lon), float(lat), float(h)]},
                      "properties": {"sign_class": c["sign_class"], "color": SIGN_COLORS[c["sign_class"]],
                                     "height_above_ground": round(c["z"], 3)}})
    return {"type": "FeatureCollection", "features": feats}


def read_signs(path):
    """The true signs of a ``signs_dayN.geojson`` that ``_signs_geojson`` wrote (evaluation only):
    dicts of id, sign_class, lon, lat, h."""
    feats = json.loads(Path(path).read_text())["features"]
    return [dict(id=f.get("id"), sign_class=f["properties"]["sign_class"], lon=f["geometry"]["coordinates"][0],
                 lat=f["geometry"]["coordinates"][1], h=(list(f["geometry"]["coordinates"]) + [0.0])[2])
            for f in feats]


def _changes_geojson(changes, frame):
    feats = []
    for i, ch in enumerate(changes, 1):
        lon, lat, h = frame.to_wgs84(ch["e"], ch["n"], ch["z"])
        props = {"change_type": ch["change_type"], "sign_class": ch["sign_class"]}
        if "old_class" in ch:
            props["old_class"] = ch["old_class"]
        if "from_e" in ch:
            flon, flat, _ = frame.to_wgs84(ch["from_e"], ch["from_n"], ch["z"])
            props["from_lon"], props["from_lat"] = float(flon), float(flat)
        feats.append({"type": "Feature", "id": i,
                      "geometry": {"type": "Point", "coordinates": [float(lon), float(lat), float(h)]},
                      "properties": props})
    return {"type": "FeatureCollection", "features": feats}


def _open_video(path, width, height, fps, start):
    import av

    out = av.open(str(path), "w")
    # the container's creation time is how ingest learns when the video started, as for a real dashcam
    out.metadata["creation_time"] = start.strftime("%Y-%m-%dT%H:%M:%S.000000Z")
    stream = out.add_stream("libx264", rate=int(fps))
    stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
    stream.options = {"crf": "24", "preset": "medium"}
    return out, stream


def synth(outdir, seed=0, length_m=300.0, days=2, width=1280, height=720, fps=10, progress=None,
          overwrite=False, labels_every=5):
    """Write a synthetic world to ``outdir`` (layout in the module docstring). Returns world.json's dict.

    ``progress(step, done, total)`` is called as frames are rendered. Every
    ``labels_every``-th frame's class map (``SEG_CLASSES``, quarter resolution,
    PNG) goes to ``truth/labels_dayN/`` (0: none).
    """
    import av

    outdir = Path(outdir)
    if outdir.exists() and any(outdir.iterdir()) and not overwrite:
        raise BadInput(f"{outdir} exists and is not empty; choose another folder or pass --overwrite")
    if days < 1:
        raise BadInput("--days must be at least 1")
    if length_m < 60:
        raise BadInput("--length-m must be at least 60 metres")
    if width < 160 or height < 90:
        raise BadInput("the image size must be at least 160x90")
    rng = np.random.default_rng(seed)
    frame = LocalFrame(lon0=float(13.40 + rng.uniform(-0.05, 0.05)), lat0=float(52.50 + rng.uniform(-0.05, 0.05)),
                       h0=float(rng.uniform(30, 60)))
    xy, s = route_polyline(length_m)
    scene = build_static_scene(rng, xy, s)
    pad = 40.0
    bounds = (xy[:, 0].min() - pad, xy[:, 1].min() - pad, xy[:, 0].max() + pad, xy[:, 1].max() + pad)
    scene.ground_ppm = 20.0
    scene.ground, scene.ground_labels = ground_texture(rng, xy, bounds, scene.ground_ppm)
    scene.ground_bounds = bounds
    n_signs = max(6, int(s[-1] / 18))
    signs_by_day = {1: place_signs(rng, xy, s, n_signs)}
    changes = []
    for d in range(2, days + 1):
        signs_by_day[d], ch = make_changes(rng, signs_by_day[d - 1], xy, s)
        if d == 2:
            changes = ch
    configs = day_configs(rng, days, width)
    back_tex = scene.add_texture(solid_texture((140, 140, 140), 16, 16))
    pole_tex = scene.add_texture(solid_texture((150, 150, 150)))
    (outdir / "truth").mkdir(parents=True, exist_ok=True)
    world = dict(seed=seed, length_m=length_m, seg_classes=SEG_CLASSES, labels_every=labels_every, route_length_m=float(s[-1]), days=days, fps=fps,
                 width=width, height=height, origin=frame.as_dict(),
                 quaternion_convention="camera-to-local-ENU; camera x right, y down, z forward",
                 gps=dict(rate_hz=1, noise_m=1.5, bias_m=1.5, vertical_noise_m=2.0),
                 change_radius_m=CHANGE_RADIUS, cameras={})
    total = 0
    plans = []
    for cfg in configs:
        times, C, Rs, _ = drive_poses(xy, s, cfg, fps)
        plans.append((cfg, times, C, Rs))
        total += len(times)
    done = 0
    for cfg, times, C, Rs in plans:
        day_dir = outdir / f"day{cfg.day}"
        day_dir.mkdir(parents=True, exist_ok=True)
        K = np.array([[cfg.focal, 0, width / 2 + rng.uniform(-4, 4)], [0, cfg.focal, height / 2 + rng.uniform(-4, 4)],
                      [0, 0, 1.0]])
        world["cameras"][f"day{cfg.day}"] = dict(model="PINHOLE", width=width, height=height,
                                                 fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]),
                                                 cy=float(K[1, 2]), start_time=cfg.start.isoformat().replace("+00:00", "Z"),
                                                 frames=len(times), mount_pitch_deg=cfg.pitch_deg,
                                                 mount_yaw_deg=cfg.yaw_deg, mount_height_m=cfg.cam_height)
        signs = signs_by_day[cfg.day]
        tex_cache = {}
        extra = []
        for c in signs:
            extra += sign_quads(scene, c, tex_cache, back_tex)
            extra += pole_quads(np.array([c["e"], c["n"]]) - np.array(c["facing"]) * 0.08,
                                c["z"] - c["size"] / 2 + 0.05, 0.04, pole_tex)
        renderer = Renderer(scene, K, width, height)
        video, stream = _open_video(day_dir / "video.mp4", width, height, fps, cfg.start)
        boxes = []
        poses_rows = []
        noise_rng = np.random.default_rng(seed * 100 + cfg.day)
        try:
            lab_dir = outdir / "truth" / f"labels_day{cfg.day}"
            if labels_every:
                lab_dir.mkdir(parents=True, exist_ok=True)
            for i, (t, Ci, Ri) in enumerate(zip(times, C, Rs)):
                want = bool(labels_every) and i % labels_every == 0
                img = renderer.render(Ri, Ci, extra=extra, labels=want)
                if want:
                    img, lab = img
                    small = cv2.resize(lab, (width // 4, height // 4), interpolation=cv2.INTER_NEAREST)
                    cv2.imwrite(str(lab_dir / f"{i:06d}.png"), small)
                img = img * cfg.brightness * np.array(cfg.tint) + noise_rng.normal(0, 2.5, img.shape)
                frame_img = np.clip(img, 0, 255).astype(np.uint8)
                for p in stream.encode(av.VideoFrame.from_ndarray(frame_img, format="bgr24")):
                    video.mux(p)
                when = cfg.start + dt.timedelta(seconds=float(t))
                lon, lat, h = frame.to_wgs84(Ci[0], Ci[1], Ci[2])
                q = _quat_from_matrix(Ri.T)
                poses_rows.append([when.isoformat(timespec="milliseconds").replace("+00:00", "Z"),
                                   f"{float(lat):.9f}", f"{float(lon):.9f}", f"{float(h):.4f}",
                                   *(f"{v:.9f}" for v in q)])
                for c in signs:
                    b = sign_box(c, Ri, Ci, K, width, height)
                    if b is not None and (b[2] - b[0]) >= 4:
                        boxes.append(dict(frame=i, time=poses_rows[-1][0], sign_id=c["id"],
                                          sign_class=c["sign_class"], box=[round(v, 1) for v in b],
                                          distance_m=float(np.linalg.norm(np.array([c["e"], c["n"], c["z"]]) - Ci))))
                done += 1
                if progress:
                    progress("render", done, total)
            for p in stream.encode():
                video.mux(p)
        finally:
            video.close()
        with open(outdir / "truth" / f"poses_day{cfg.day}.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["time", "lat", "lon", "height", "qw", "qx", "qy", "qz"])
            w.writerows(poses_rows)
        (outdir / "truth" / f"boxes_day{cfg.day}.json").write_text(json.dumps(boxes))
        track = gps_track(rng, times, C, frame, cfg.start)
        write_gpx(track, day_dir / "track.gpx")
        write_nmea(track, day_dir / "track.nmea")
        (outdir / "truth" / f"signs_day{cfg.day}.geojson").write_text(
            json.dumps(_signs_geojson(signs_by_day[cfg.day], frame), indent=1))
    (outdir / "truth" / "changes.geojson").write_text(json.dumps(_changes_geojson(changes, frame), indent=1))
    lon, lat, _ = frame.to_wgs84(xy[:, 0], xy[:, 1], 0.0)
    world["route_wgs84"] = [[round(float(a), 7), round(float(b), 7)] for a, b in zip(lon[::10], lat[::10])]
    (outdir / "world.json").write_text(json.dumps(world, indent=1))
    from .plots import plot_world

    plot_world(outdir, outdir / "world.png")
    return world
