"""The sign pictures of the synthetic world (and of the detector's training composites), drawn with OpenCV.
"""

import cv2
import numpy as np

from mapstore.taxonomy import SIGN_CLASSES

RED = (40, 30, 200)


BLUE = (170, 80, 20)


WHITE = (250, 250, 250)


BLACK = (20, 20, 20)


YELLOW = (20, 200, 240)


GREY = (120, 120, 120)


def _arrow(img, p0, p1, color, t):
    cv2.arrowedLine(img, p0, p1, color, t, line_type=cv2.LINE_AA, tipLength=0.35)


def _text(img, text, scale, color, t, cy=None):
    s = img.shape[0]
    (w, h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, t)
    y = (cy if cy is not None else s // 2) + h // 2
    cv2.putText(img, text, ((s - w) // 2, y), cv2.FONT_HERSHEY_SIMPLEX, scale, color, t, cv2.LINE_AA)


def _walker_and_bicycle(img, s, walker, wheels, colour):
    """A pedestrian (head and body at x, head y, body from y0 to y1) and a bicycle's two wheels
    (x0, x1, y, size divisor), in fractions of the sign's size ``s``."""
    x, hy, y0, y1 = walker
    cv2.circle(img, (int(s * x), int(s * hy)), max(2, s // 16), colour, -1)
    cv2.line(img, (int(s * x), int(s * y0)), (int(s * x), int(s * y1)), colour, max(2, s // 18))
    wx0, wx1, wy, div = wheels
    for wx in (wx0, wx1):
        cv2.circle(img, (int(s * wx), int(s * wy)), max(3, s // div), colour, max(1, s // 40))


def draw_sign(sign_class, size=128):
    """Draw a sign face: a (size, size, 4) BGRA image, alpha 0 outside the plate."""
    if sign_class not in SIGN_CLASSES:
        raise ValueError(f"unknown sign class {sign_class!r}")
    s = size
    img = np.zeros((s, s, 3), np.uint8)
    mask = np.zeros((s, s), np.uint8)
    c = (s // 2, s // 2)
    r = int(s * 0.47)
    t = max(2, s // 14)
    name = sign_class.split("--")[1]

    def circle(fill, border=None):
        cv2.circle(img, c, r, fill, -1, cv2.LINE_AA)
        cv2.circle(mask, c, r, 255, -1, cv2.LINE_AA)
        if border:
            cv2.circle(img, c, r - t // 2, border, t, cv2.LINE_AA)

    def poly(pts, fill, border=None):
        pts = (np.array(pts, np.float32) * s).astype(np.int32)
        cv2.fillPoly(img, [pts], fill, cv2.LINE_AA)
        cv2.fillPoly(mask, [pts], 255, cv2.LINE_AA)
        if border:
            inner = ((pts - c) * 0.86 + c).astype(np.int32)
            cv2.polylines(img, [pts], True, border, t, cv2.LINE_AA)
            cv2.polylines(img, [inner], True, border, max(1, t // 2), cv2.LINE_AA)

    def square(fill):
        m = int(s * 0.04)
        cv2.rectangle(img, (m, m), (s - m, s - m), fill, -1)
        cv2.rectangle(mask, (m, m), (s - m, s - m), 255, -1)
        cv2.rectangle(img, (m + t // 2, m + t // 2), (s - m - t // 2, s - m - t // 2), WHITE, max(1, t // 3))

    up_tri = [(0.5, 0.06), (0.96, 0.9), (0.04, 0.9)]
    if name.startswith("maximum-speed-limit"):
        circle(WHITE, RED)
        _text(img, name.rsplit("-", 1)[1], s / 48, BLACK, max(2, s // 20))
    elif name.startswith("end-of-maximum-speed-limit"):
        circle(WHITE, BLACK)
        _text(img, name.rsplit("-", 1)[1], s / 52, GREY, max(2, s // 22))
        cv2.line(img, (int(s * 0.2), int(s * 0.8)), (int(s * 0.8), int(s * 0.2)), BLACK, t, cv2.LINE_AA)
    elif name == "stop":
        k = np.arange(8) * np.pi / 4 + np.pi / 8
        poly(list(zip(0.5 + 0.47 * np.cos(k), 0.5 + 0.47 * np.sin(k))), RED)
        _text(img, "STOP", s / 75, WHITE, max(2, s // 28))
    elif name == "yield":
        poly([(0.04, 0.1), (0.96, 0.1), (0.5, 0.94)], WHITE, RED)
    elif name == "no-parking":
        circle(BLUE, RED)
        cv2.line(img, (int(s * 0.22), int(s * 0.22)), (int(s * 0.78), int(s * 0.78)), RED, t, cv2.LINE_AA)
    elif name == "no-stopping":
        circle(BLUE, RED)
        cv2.line(img, (int(s * 0.22), int(s * 0.22)), (int(s * 0.78), int(s * 0.78)), RED, t, cv2.LINE_AA)
        cv2.line(img, (int(s * 0.22), int(s * 0.78)), (int(s * 0.78), int(s * 0.22)), RED, t, cv2.LINE_AA)
    elif name == "no-motor-vehicles":
        circle(WHITE, RED)
        cv2.rectangle(img, (int(s * .3), int(s * .45)), (int(s * .7), int(s * .6)), BLACK, -1)
        for x in (0.37, 0.63):
            cv2.circle(img, (int(s * x), int(s * .63)), max(2, s // 14), BLACK, -1)
    elif name == "no-pedestrians-or-bicycles":
        circle(WHITE, RED)
        _walker_and_bicycle(img, s, (.38, .32, .38, .62), (0.55, 0.72, .62, 11), BLACK)
    elif name == "roundabout":
        circle(BLUE)
        for a in (90, 210, 330):
            p0 = (int(c[0] + 0.28 * s * np.cos(np.radians(a))), int(c[1] + 0.28 * s * np.sin(np.radians(a))))
            p1 = (int(c[0] + 0.28 * s * np.cos(np.radians(a + 80))), int(c[1] + 0.28 * s * np.sin(np.radians(a + 80))))
            _arrow(img, p0, p1, WHITE, max(2, s // 16))
    elif name == "turn-right":
        circle(BLUE)
        cv2.line(img, (int(s * .4), int(s * .8)), (int(s * .4), int(s * .45)), WHITE, max(2, s // 10))
        _arrow(img, (int(s * .4), int(s * .45)), (int(s * .78), int(s * .45)), WHITE, max(2, s // 10))
    elif name in ("keep-left", "keep-right"):
        circle(BLUE)
        if name == "keep-right":
            _arrow(img, (int(s * .3), int(s * .3)), (int(s * .72), int(s * .72)), WHITE, max(2, s // 9))
        else:
            _arrow(img, (int(s * .7), int(s * .3)), (int(s * .28), int(s * .72)), WHITE, max(2, s // 9))
    elif name == "pass-on-either-side":
        circle(BLUE)
        _arrow(img, (int(s * .5), int(s * .55)), (int(s * .25), int(s * .8)), WHITE, max(2, s // 14))
        _arrow(img, (int(s * .5), int(s * .55)), (int(s * .75), int(s * .8)), WHITE, max(2, s // 14))
        cv2.line(img, (int(s * .5), int(s * .2)), (int(s * .5), int(s * .55)), WHITE, max(2, s // 14))
    elif name == "shared-path-pedestrians-and-bicycles":
        circle(BLUE)
        cv2.line(img, (int(s * .5), int(s * .15)), (int(s * .5), int(s * .85)), WHITE, max(1, s // 40))
        _walker_and_bicycle(img, s, (.3, .35, .4, .68), (0.62, 0.8, .6, 12), WHITE)
    elif name == "pedestrians-crossing":
        square(BLUE)
        poly([(0.5, 0.15), (0.85, 0.8), (0.15, 0.8)], WHITE)
        cv2.circle(img, (int(s * .5), int(s * .42)), max(2, s // 18), BLACK, -1)
        for k in range(4):
            x = int(s * (0.28 + 0.13 * k))
            cv2.rectangle(img, (x, int(s * .7)), (x + s // 14, int(s * .77)), BLACK, -1)
    elif name == "dead-end-except-bicycles":
        square(BLUE)
        cv2.rectangle(img, (int(s * .42), int(s * .3)), (int(s * .58), int(s * .85)), WHITE, -1)
        cv2.rectangle(img, (int(s * .25), int(s * .18)), (int(s * .75), int(s * .3)), RED, -1)
        cv2.circle(img, (int(s * .75), int(s * .72)), max(3, s // 14), WHITE, max(1, s // 40))
    elif name == "parking":
        square(BLUE)
        _text(img, "P", s / 28, WHITE, max(3, s // 10))
    elif name == "buses":
        m = int(s * 0.04)
        cv2.rectangle(img, (m, int(s * .25)), (s - m, int(s * .75)), WHITE, -1)
        cv2.rectangle(mask, (m, int(s * .25)), (s - m, int(s * .75)), 255, -1)
        cv2.rectangle(img, (m, int(s * .25)), (s - m, int(s * .75)), BLACK, max(1, t // 2))
        _text(img, "BUS", s / 60, BLACK, max(2, s // 26))
    elif name == "obstacle-delineator":
        m = int(s * 0.2)
        cv2.rectangle(img, (m, 0), (s - m, s - 1), YELLOW, -1)
        cv2.rectangle(mask, (m, 0), (s - m, s - 1), 255, -1)
        for k in range(-s, s, max(4, s // 5)):
            cv2.line(img, (m, k), (s - m, k + (s - 2 * m)), BLACK, max(2, s // 12))
        img[mask == 0] = 0
    elif name == "one-direction-right":
        m = int(s * 0.2)
        cv2.rectangle(img, (0, m), (s - 1, s - m), WHITE, -1)
        cv2.rectangle(mask, (0, m), (s - 1, s - m), 255, -1)
        for x0 in (0.15, 0.45):
            pts = np.array([(x0, .3), (x0 + .25, .5), (x0, .7), (x0 + .1, .7), (x0 + .35, .5), (x0 + .1, .3)]) * s
            cv2.fillPoly(img, [pts.astype(np.int32)], BLACK, cv2.LINE_AA)
    elif name == "roadworks":
        poly(up_tri, WHITE, RED)
        cv2.circle(img, (int(s * .47), int(s * .48)), max(2, s // 16), BLACK, -1)
        cv2.line(img, (int(s * .45), int(s * .55)), (int(s * .35), int(s * .78)), BLACK, max(2, s // 18))
        cv2.rectangle(img, (int(s * .55), int(s * .7)), (int(s * .72), int(s * .78)), BLACK, -1)
    elif name == "t-roads":
        poly(up_tri, WHITE, RED)
        cv2.line(img, (int(s * .3), int(s * .45)), (int(s * .7), int(s * .45)), BLACK, max(2, s // 10))
        cv2.line(img, (int(s * .5), int(s * .45)), (int(s * .5), int(s * .78)), BLACK, max(2, s // 10))
    elif name == "junction-with-a-side-road-perpendicular-right":
        poly(up_tri, WHITE, RED)
        cv2.line(img, (int(s * .5), int(s * .35)), (int(s * .5), int(s * .82)), BLACK, max(2, s // 10))
        cv2.line(img, (int(s * .5), int(s * .58)), (int(s * .72), int(s * .58)), BLACK, max(2, s // 12))
    else:  # pragma: no cover - every class above has a drawing
        raise AssertionError(sign_class)
    return np.dstack([img, mask])
