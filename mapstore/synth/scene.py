"""The synthetic street: route, static scene (facades, fences, trees, poles), signs and their changes.
"""

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import shapely
from shapely.geometry import LineString, Point

from mapstore.synth.clutter import decorate_facade, poster
from mapstore.synth.faces import face_texture
from mapstore.synth.textures import facade_texture, fence_texture, solid_texture, tree_texture, value_noise
from mapstore.taxonomy import SEG_CLASSES, SIGN_CLASSES

ROAD_HALF_WIDTH = 3.5


LANE_OFFSET = 1.8  # the car drives this far right of the centreline


SIGN_OFFSET = 4.3


FACADE_OFFSET = 9.5


CHANGE_RADIUS = 20.0  # the paper's R; a moved sign moves further than this
MOVE_RADIUS = 5 * CHANGE_RADIUS   # detect-changes' default move radius (MOVE_FACTOR R)


KIND_CLASS = {"facade": 3, "fence": 0, "tree": 4, "pole": 5, "sign": 6, "signback": 0, "vehicle": 7, "board": 0}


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


ROUTES = ("loop", "gentle")
GENTLE_MAX_TURN_DEG = 30.0   # the gentle route turns at most this much over any GENTLE_SPAN_M
GENTLE_SPAN_M = 20.0


def gentle_polyline(rng, length_m, step=0.5):
    """A street of gentle bends and no corner: the heading a sum of two slow sines (random phases), so
    that it turns at most GENTLE_MAX_TURN_DEG over any GENTLE_SPAN_M. Returns (points Nx2, arclength N)."""
    s = np.arange(0.0, length_m, step)
    waves = [(rng.uniform(140, 220), rng.uniform(0, 2 * math.pi)), (rng.uniform(60, 90), rng.uniform(0, 2 * math.pi))]
    # amplitude a per wave: the heading's rate a * 2 pi / wavelength, summed, times the span stays under the cap
    rate = sum(2 * math.pi / lam for lam, _ in waves)
    a = math.radians(GENTLE_MAX_TURN_DEG) / GENTLE_SPAN_M / rate * 0.95
    heading = math.pi / 2 + sum(a * np.sin(2 * math.pi * s / lam + ph) for lam, ph in waves)
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(np.stack([np.cos(heading), np.sin(heading)], -1)[:-1] * step, 0)])
    return xy, s


def tangent(xy):
    d = np.gradient(xy, axis=0)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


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


def build_static_scene(rng, xy, s, clutter_rng=None):
    """Facades, fences, trees and poles along both sides of the route (everything but signs)."""
    scene = Scene()
    route = LineString(xy)
    t = tangent(xy)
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
                tex = facade_texture(rng, s[j] - s[i], height)
                if clutter_rng is not None:
                    decorate_facade(clutter_rng, tex)
                tex = scene.add_texture(tex)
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


def board_quads(scene, rng, places, post_tex):
    """Advertising boards on a post by the kerb (``places``: :func:`.clutter.board_places`), a poster on
    each face, 0.7-1.2 m wide, their lower edge 0.5-1.2 m above the pavement; labelled ``other``."""
    out = []
    for c, (fx, fy) in places:
        w, h, z0 = rng.uniform(0.7, 1.2), rng.uniform(0.9, 1.6), rng.uniform(0.5, 1.2)
        vr = np.array([-fy, fx]) * w / 2
        f = np.array([fx, fy]) * 0.03
        for a, b in ((c - vr + f, c + vr + f), (c + vr - f, c - vr - f)):
            px = 96
            tex = scene.add_texture(np.dstack([poster(rng, px, int(px * h / w)),
                                               np.full((int(px * h / w), px), 255, np.uint8)]))
            out.append(vertical_quad(a, b, z0, z0 + h, tex, "board"))
        out += pole_quads(c, z0 + 0.1, 0.05, post_tex)
    return out


def sign_quads(scene, sign, tex_cache, back_tex, faces=None):
    """The plate (front and back) and the pole of one sign, facing the traffic that passes it; its face
    photographed where ``faces`` (:func:`mapstore.synth.faces.read_faces`) has its class, else drawn."""
    e, n, z = sign["e"], sign["n"], sign["z"]
    fx, fy = sign["facing"]  # unit vector the sign's face looks along (towards oncoming cars)
    size = sign["size"]
    c = np.array([e, n])
    vr = np.array([-fy, fx])  # the right of a viewer in front of the sign, looking along -facing
    a, b = c - vr * size / 2 + np.array([fx, fy]) * 0.03, c + vr * size / 2 + np.array([fx, fy]) * 0.03
    cls = sign["sign_class"]
    if cls not in tex_cache:
        tex_cache[cls] = scene.add_texture(face_texture(cls, faces, 128))
    front = vertical_quad(a, b, z - size / 2, z + size / 2, tex_cache[cls], "sign")
    front.sign_id = sign["id"]
    back = vertical_quad(b - np.array([fx, fy]) * 0.05, a - np.array([fx, fy]) * 0.05, z - size / 2, z + size / 2,
                         back_tex, "signback")
    return [front, back]


def place_signs(rng, xy, s, n_signs, max_turn=1e-3):
    """Signs on the right of travel, away from corners and the junction; one same-class pair close together.

    ``max_turn``: the most the heading may turn a step (radians) for 10 steps either side of a sign (the
    gentle route bends everywhere a little)."""
    t = tangent(xy)
    nrm = np.stack([t[:, 1], -t[:, 0]], -1)
    curv = np.abs(np.gradient(np.unwrap(np.arctan2(t[:, 1], t[:, 0]))))
    straight = np.convolve(curv < max_turn, np.ones(21), mode="same") >= 21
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
        changes.append(dict(change_type="replaced", sign_class=new, old_class=c["sign_class"], e=c["e"], n=c["n"],
                            z=c["z"]))
        c["sign_class"] = new
    t = tangent(xy)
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
        spots = [(ch["e"], ch["n"]) for ch in changes] + [(ch["from_e"],
                                                           ch["from_n"]) for ch in changes if "from_e" in ch]
        k, pos = free_spot(6, exclude_xy=spots, spread=CHANGE_RADIUS + 2)
        if k is None:
            continue
        cls = str(rng.choice(SIGN_CLASSES))
        # a sign of the type of one taken away within the move radius is that sign moved, to any observer
        # (detect-changes reads it so): an added sign never has such a type
        while any(ch["sign_class"] == cls and ch["change_type"] in ("removed", "moved") and np.hypot(
                pos[0] - ch.get("from_e", ch["e"]), pos[1] - ch.get("from_n", ch["n"])) <= MOVE_RADIUS
                for ch in changes):
            cls = str(rng.choice(SIGN_CLASSES))
        c = dict(id=next_id, e=float(pos[0]), n=float(pos[1]), k=int(k), facing=(float(-t[k][0]), float(-t[k][1])),
                 sign_class=cls, z=float(rng.uniform(2.0, 2.6)), size=float(rng.uniform(0.65, 0.8)))
        next_id += 1
        by_id[c["id"]] = c
        changes.append(dict(change_type="added", sign_class=cls, e=c["e"], n=c["n"], z=c["z"]))
    return sorted(by_id.values(), key=lambda c: c["id"]), changes


def ground_texture(rng, xy, bounds, ppm):
    """Top-down orthophoto of the ground (asphalt roads with markings, pavements, grass) and its labels."""
    x0, y0, x1, y1 = bounds
    w, h = int((x1 - x0) * ppm), int((y1 - y0) * ppm)

    def px(p):
        return np.stack([(p[:, 0] - x0) * ppm, (y1 - p[:, 1]) * ppm], -1).astype(np.int32)

    n = value_noise(rng, h, w, scales=(3, 12, 48), amps=(0.5, 0.3, 0.2))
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
    t = tangent(xy)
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
