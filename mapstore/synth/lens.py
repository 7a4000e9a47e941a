"""A radially distorted camera for synthetic worlds: COLMAP's RADIAL model, x_d = x (1 + k1 r^2 + k2 r^4)
on normalised coordinates.

The renderer draws pinhole images with OpenCV warps; a distorted frame is a pinhole image on a larger
canvas, remapped through the inverse of the distortion (OpenCV's iterative undistortPoints, checked by
distorting back).
"""

import math

import cv2
import numpy as np

from mapstore.errors import BadInput

MAX_CANVAS = 3.0  # the pinhole canvas may be at most this many times the frame's width and height


def focal_for_fov(width, fov_deg):
    """The focal (pixels) of a pinhole ``width`` pixels wide seeing ``fov_deg`` degrees horizontally."""
    if not 10 <= fov_deg <= 150:
        raise BadInput(f"--fov-deg {fov_deg:g} is out of range; give 10 to 150 degrees")
    return (width / 2) / math.tan(math.radians(fov_deg) / 2)


def distort(xy, k1, k2):
    """Normalised pinhole coordinates (N, 2) to distorted ones."""
    r2 = np.sum(xy * xy, axis=1, keepdims=True)
    return xy * (1 + k1 * r2 + k2 * r2 * r2)


class Lens:
    """Frames of ``width`` x ``height`` with intrinsics ``K`` and distortion (k1, k2), drawn through a pinhole
    canvas (``canvas_K``, ``canvas_size``) and :meth:`remap`."""

    def __init__(self, K, width, height, k1=0.0, k2=0.0):
        self.K, self.width, self.height, self.k1, self.k2 = K, width, height, float(k1), float(k2)
        uu, vv = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        pix = np.stack([uu.ravel(), vv.ravel()], -1)
        und = cv2.undistortPoints(pix.reshape(-1, 1, 2), K, np.array([k1, k2, 0.0, 0.0]),
                                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)).reshape(-1, 2)
        back = distort(und, k1, k2) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        if not np.all(np.isfinite(und)) or np.abs(back - pix).max() > 0.5:
            raise BadInput(f"the distortion k1={k1:g}, k2={k2:g} folds the image over at this field of view "
                           "(no pinhole ray for some pixels); give a weaker distortion or a narrower --fov-deg")
        f = K[0, 0]
        lo, hi = und.min(0) * f, und.max(0) * f
        size = np.ceil(hi - lo).astype(int) + 3
        if size[0] > MAX_CANVAS * width or size[1] > MAX_CANVAS * height:
            raise BadInput(f"the distortion k1={k1:g}, k2={k2:g} needs a pinhole canvas of {size[0]}x{size[1]} "
                           f"pixels to draw a {width}x{height} frame; give a weaker distortion")
        self.canvas_size = (int(size[0]), int(size[1]))
        self.canvas_K = np.array([[f, 0, 1 - lo[0]], [0, K[1, 1], 1 - lo[1]], [0, 0, 1.0]])
        mapped = und * [f, K[1, 1]] + self.canvas_K[:2, 2]
        self.map_x = mapped[:, 0].reshape(height, width).astype(np.float32)
        self.map_y = mapped[:, 1].reshape(height, width).astype(np.float32)

    def remap(self, img, nearest=False):
        """A canvas image (or class map with ``nearest``) as the distorted frame."""
        return cv2.remap(img, self.map_x, self.map_y, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)

    def project(self, Xc):
        """Camera-frame points (N, 3), z > 0, to distorted pixels (N, 2)."""
        xy = distort(Xc[:, :2] / Xc[:, 2:3], self.k1, self.k2)
        return xy * [self.K[0, 0], self.K[1, 1]] + [self.K[0, 2], self.K[1, 2]]
