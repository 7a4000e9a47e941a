"""A sign's position from the boxes that track it across posed frames.
"""

import numpy as np
import pycolmap


def triangulate(points2d, cams_from_world, cameras, max_error_deg=2.0):
    """Robust multi-view triangulation (pycolmap's LO-RANSAC). Returns (xyz, inlier mask) or None."""
    if len(points2d) < 2:
        return None
    opts = pycolmap.EstimateTriangulationOptions()
    opts.ransac.max_error = np.deg2rad(max_error_deg)
    opts.min_tri_angle = np.deg2rad(1.0)
    opts.ransac.random_seed = 0
    r = pycolmap.estimate_triangulation(np.asarray(points2d, float), list(cams_from_world), list(cameras), opts)
    if r is None:
        return None
    xyz = np.asarray(r["xyz"], float).ravel()
    return xyz, np.asarray(r["inliers"], bool).ravel()


def triangulation_error(xyz, centres, inliers, pixel_sigma=2.0, focal=1000.0, angle_sigma_deg=1.0):
    """Expected error (m) of a triangulated point from the parallax of its rays.

    A ray's direction is uncertain by the pixel error over the focal length
    plus the pose's orientation error; at range z with a largest ray angle a
    (forward motion gives small angles for signs far ahead) the depth error
    is about z * sigma / sin(a).
    """
    C = np.asarray(centres)[np.asarray(inliers, bool)]
    if len(C) < 2:
        return float("inf")
    rays = xyz - C
    z = np.linalg.norm(rays, axis=1)
    rays = rays / z[:, None]
    parallax = np.arccos(np.clip(rays @ rays.T, -1, 1)).max()
    sigma = pixel_sigma / focal + np.deg2rad(angle_sigma_deg)
    return float(np.median(z) * sigma / max(np.sin(parallax), 1e-3))
