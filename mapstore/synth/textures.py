"""Procedural textures of the synthetic world: facades, trees, fences, ground.
"""

import cv2
import numpy as np


def value_noise(rng, h, w, scales=(4, 16, 64), amps=(0.5, 0.3, 0.2)):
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
    n = value_noise(rng, h, w)[..., None]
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
    leaf = value_noise(rng, h, w, scales=(2, 6, 20), amps=(0.5, 0.3, 0.2))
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


