"""Street clutter that is not a traffic sign (``mapstore synth --clutter``): posters and shop logos on the
facades, red-brick walls, and advertising boards on posts by the kerb.

A real street is full of coloured, lettered, sign-sized things; a map that turns them into signs is wrong
where users look first. The clutter draws from its own random generator, so a cluttered world of a seed is
the same street, with the same signs and changes, as the plain world of that seed.
"""

import math

import cv2
import numpy as np

from mapstore.synth.textures import value_noise

# bold colours of advertising (BGR), the reds and blues of signs among them on purpose
POSTER_COLOURS = [(40, 40, 200), (200, 90, 30), (30, 200, 230), (255, 255, 255), (30, 30, 30), (60, 160, 60),
                  (150, 50, 150), (0, 120, 255)]
# A red ring or disc, or a blue disc, on a plain ground is a regulatory sign to anyone who reads the Vienna
# convention's signs (a 30 limit, a no-entry, a mandatory turn): a map should hold it, so it is no clutter.
# Logos take the other colours; red and blue stay as grounds and letters.
LOGO_COLOURS = [c for c in POSTER_COLOURS if c not in ((40, 40, 200), (200, 90, 30))]
LETTERS = list("ABCDEFGHKMNPRSTUVWXYZ0123456789")
# a board must not hide a sign, nor stand where a sign's 20 m change radius would make it a confusion of
# that sign rather than a false one
BOARD_CLEARANCE_M = 8.0


def poster(rng, w, h):
    """A poster or shop logo ``w`` x ``h`` pixels (BGR): a coloured ground, lines of large letters, and in
    some a disc or ring of another colour, as logos and sale signs have."""
    bg = np.array(POSTER_COLOURS[rng.integers(len(POSTER_COLOURS))], np.float32)
    img = bg * (0.85 + 0.3 * value_noise(rng, h, w, scales=(2, 8), amps=(0.6, 0.4))[..., None])
    img = np.clip(img, 0, 255).astype(np.uint8)
    fg = LOGO_COLOURS[rng.integers(len(LOGO_COLOURS))]
    if rng.random() < 0.5:   # a logo: a disc or a ring, perhaps with letters on it
        r = int(min(w, h) * rng.uniform(0.25, 0.45))
        c = (int(w * rng.uniform(0.35, 0.65)), int(h * rng.uniform(0.3, 0.6)))
        cv2.circle(img, c, r, fg, -1 if rng.random() < 0.5 else max(2, r // 4), cv2.LINE_AA)
    for k in range(int(rng.integers(1, 4))):
        text = "".join(rng.choice(LETTERS, int(rng.integers(2, 7))))
        scale = max(0.3, h / 80 * rng.uniform(0.5, 1.0))
        y = int(h * (0.3 + 0.3 * k))
        cv2.putText(img, text, (int(0.05 * w), min(h - 2, y)), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    tuple(255 - int(v) for v in bg), max(1, int(scale * 2)), cv2.LINE_AA)
    return img


def decorate_facade(rng, tex, ppm=24):
    """``tex`` (a facade texture, BGRA, ``ppm`` pixels a metre) with clutter: in some a red-brick wall, and
    one to three posters or logos 0.5-1.4 m across at 1-4 m above the pavement. Changes ``tex`` in place."""
    h, w = tex.shape[:2]
    if rng.random() < 0.4:   # red brick: the wall re-coloured, its mortar lines kept darker
        grey = tex[..., :3].astype(np.float32).mean(-1, keepdims=True) / 160.0
        brick = np.array((45, 60, 150), np.float32) * (0.7 + 0.5 * value_noise(rng, h, w)[..., None])
        wall = np.abs(tex[..., :3].astype(np.float32) - tex[..., :3].mean((0, 1))).sum(-1) < 90
        tex[..., :3][wall] = np.clip(brick * grey, 0, 255)[wall].astype(np.uint8)
    for _ in range(int(rng.integers(1, 4))):
        pw = int(ppm * rng.uniform(0.5, 1.4))
        ph = int(pw * rng.uniform(0.7, 1.5))
        if pw >= w - 2 or ph >= h - 2:
            continue
        x0 = int(rng.uniform(0, w - pw))
        y1 = h - int(ppm * rng.uniform(1.0, 4.0))
        y0 = y1 - ph
        if y0 < 0:
            continue
        tex[y0:y1, x0:x0 + pw, :3] = poster(rng, pw, ph)
    return tex


def board_places(rng, xy, s, signs, nrm, road_half_width, spacing=(25.0, 45.0)):
    """Where the kerbside boards stand: (centre east-north, facing unit vector) every 25-45 m of the route on
    either side, at least BOARD_CLEARANCE_M from every sign of every day."""
    sign_xy = np.array([[c["e"], c["n"]] for c in signs]).reshape(-1, 2)
    out = []
    for side in (1, -1):
        at = rng.uniform(*spacing) / 2
        while at < s[-1]:
            k = int(np.searchsorted(s, at))
            k = min(k, len(xy) - 1)
            c = xy[k] + side * nrm[k] * (road_half_width + rng.uniform(0.8, 1.6))
            if not len(sign_xy) or np.linalg.norm(sign_xy - c, axis=1).min() >= BOARD_CLEARANCE_M:
                t = xy[min(k + 1, len(xy) - 1)] - xy[max(k - 1, 0)]
                t = t / (np.linalg.norm(t) + 1e-9)
                # a board faces along the road (both ways: two faces) or turns a little towards it
                ang = rng.uniform(-0.5, 0.5) - side * rng.uniform(0.0, 0.6)
                f = np.array([t[0] * math.cos(ang) - t[1] * math.sin(ang), t[0] * math.sin(ang) + t[1] * math.cos(ang)])
                out.append((c, f))
            at += rng.uniform(*spacing)
    return out
