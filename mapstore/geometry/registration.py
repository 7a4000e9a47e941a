"""A later drive's frames into the SfM model (the paper's camera pose, methods 1 and 2).

:class:`Reference` holds the model's reference images with their triangulated
keypoints; :class:`PoseEstimator` registers a frame against the GPS-nearest of
them (SIFT, FLANN, ``estimate_and_refine_absolute_pose``), follows the inliers
with KLT between registrations, and falls back to the GPS position with
R_t = R_{t-1} R'^T_{t-1} R'_t. Shared by ``georegister`` and ``observe``.
"""

from collections import defaultdict

import cv2
import numpy as np
import pycolmap

from mapstore.errors import BadInput
from mapstore.store.blobs import npy_load
from mapstore.store.colmap import load_model

# prior orientation uncertainty of each pose method (degrees), for the triangulation's expected error
POSE_ANGLE_SIGMA_DEG = {"registered": 1.5, "tracked": 1.5, "propagated": 2.5}


class Reference:
    """The reference images of the geometric layer: poses, keypoints with 3D points, descriptors."""

    def __init__(self, store):
        self.rec, self.frame, _ = load_model(store)
        self.images = {im.name: im for im in self.rec.images.values() if im.has_pose}
        feats = {}
        for name, kp, desc, pid in store.stream("reference_features", ["image", "keypoints", "descriptors",
                                                                        "point3d_ids"]):
            if name in self.images:
                feats[name] = (npy_load(kp), npy_load(desc).astype(np.float32), npy_load(pid))
        if not feats:
            raise BadInput("the geometric layer has no reference features; run mapstore reconstruct again")
        self.names = sorted(feats)
        self.feats = feats
        self.centres = np.array([self.images[n].projection_center() for n in self.names])
        self.rotations = [self.images[n].cam_from_world().rotation.matrix() for n in self.names]
        self.views = np.array([R.T @ np.array([0.0, 0, 1]) for R in self.rotations])
        self.camera = self.images[self.names[0]].camera

    def nearest(self, position, heading_vec=None, k=1):
        """Indices of the ``k`` reference images nearest ``position`` (facing within 60 degrees, if given)."""
        d = np.linalg.norm(self.centres[:, :2] - np.asarray(position)[:2], axis=1)
        if heading_vec is not None:
            facing = self.views[:, :2] @ (heading_vec[:2] / max(np.linalg.norm(heading_vec[:2]), 1e-9)) > 0.5
            d = np.where(facing, d, d + 1e6)
        return np.argsort(d)[:k]


def _sift():
    opts = pycolmap.FeatureExtractionOptions()
    opts.sift.max_num_features = 4096
    opts.sift.first_octave = 0
    return pycolmap.Sift(opts, device=pycolmap.Device.cpu)


def _to_uint8_scale(desc):
    # COLMAP stores SIFT descriptors as round(min(255, 512 d)); compare like with like
    return np.minimum(np.round(desc * 512.0), 255.0).astype(np.float32)


def _seed_flann(seed):
    """Seed the random draws of OpenCV's FLANN (its randomised k-d trees split on OpenCV's RNG of the calling
    thread): a frame is matched the same way in any process, so a drive observed on a Dask worker gets
    the poses it gets here."""
    cv2.setRNGSeed(seed)


# the seed of every RANSAC of a pose (COLMAP's default draws a new one each time)
RANSAC_SEED = 0


# Registration finds the frame's SIFT features on the frame scaled to at most this width: at 1280x720 a
# quarter of the pixels and several times less time, with camera positions as good (bench/realtime.py)
REGISTER_WIDTH = 640


class PoseEstimator:
    """Method 1 (registration into the SfM model) and method 2 (GPS + propagated orientation).

    ``register_width``: registration extracts SIFT on the frame scaled to this width (None: full size)."""

    def __init__(self, ref, width, height, every=10, min_inliers=40, focal_px=None, tracking=True,
                 register_width=REGISTER_WIDTH):
        self.ref = ref
        self.register_scale = min(1.0, register_width / width) if register_width else 1.0
        self.tracking = tracking
        self.every = every
        self.min_inliers = min_inliers
        c = ref.camera
        scale = width / c.width
        f = focal_px or c.mean_focal_length() * scale
        self.camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=width, height=height,
                                      params=[f, width / 2.0, height / 2.0])
        self.fixed_focal = focal_px is not None
        self.focals = []
        self.sift = _sift()
        self.flann = cv2.FlannBasedMatcher(dict(algorithm=1, trees=4), dict(checks=48))
        self.last = None            # (R, C, reference index) of the previous frame
        self.offset = np.zeros(3)   # registered centre minus GPS, from the last registration
        self.since = None
        self.counts = defaultdict(int)
        self.track_gray = self.track_p2 = self.track_p3 = None
        self.track_start = 0

    def register(self, gray, gps, heading_vec):
        if self.register_scale < 1.0:
            small = cv2.resize(gray, None, fx=self.register_scale, fy=self.register_scale, interpolation=cv2.INTER_AREA)
            kp, desc = self.sift.extract(small)
            # COLMAP's keypoints are in continuous pixel coordinates (0 at the image's corner), which a
            # resize scales by each axis's ratio of sizes
            kp = kp[:, :2] * [gray.shape[1] / small.shape[1], gray.shape[0] / small.shape[0]]
        else:
            kp, desc = self.sift.extract(gray)
        if len(kp) < 20:
            return None
        desc = _to_uint8_scale(desc)
        p2, p3 = [], []
        for i in self.ref.nearest(gps, heading_vec, k=2):
            rkp, rdesc, rpid = self.ref.feats[self.ref.names[i]]
            if len(rdesc) < 2:
                continue
            _seed_flann(int(i))
            for pair in self.flann.knnMatch(desc, rdesc, k=2):
                if len(pair) == 2 and pair[0].distance < 0.8 * pair[1].distance:
                    p2.append(kp[pair[0].queryIdx, :2])
                    p3.append(self.ref.rec.points3D[int(rpid[pair[0].trainIdx])].xyz)
        if len(p2) < self.min_inliers:
            return None
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.ransac.max_error = 8.0
        est.ransac.random_seed = RANSAC_SEED
        ref_opts = pycolmap.AbsolutePoseRefinementOptions()
        refine_focal = not self.fixed_focal and len(self.focals) < 5
        ref_opts.refine_focal_length = refine_focal
        cam = pycolmap.Camera(model="SIMPLE_PINHOLE", width=self.camera.width, height=self.camera.height,
                              params=list(self.camera.params))
        r = pycolmap.estimate_and_refine_absolute_pose(np.array(p2, float), np.array(p3, float), cam, est, ref_opts)
        if r is None or r["num_inliers"] < self.min_inliers:
            return None
        if refine_focal:
            f = cam.mean_focal_length()
            if 0.5 < f / self.camera.mean_focal_length() < 2.0:
                self.focals.append(f)
                self.camera.params = [float(np.median(self.focals)), self.camera.width / 2.0, self.camera.height / 2.0]
        pose = r["cam_from_world"]
        inl = np.asarray(r["inlier_mask"], bool)
        self._keep_tracks(gray, np.array(p2, np.float32)[inl], np.array(p3, float)[inl])
        return pose.rotation.matrix(), pose.inverse().translation, int(r["num_inliers"])

    def _keep_tracks(self, gray, p2, p3):
        self.track_gray, self.track_p2, self.track_p3 = gray, p2, p3
        self.track_start = len(p2)

    def track(self, gray):
        """Pose by following the last registration's 2D-3D inliers with optical flow (KLT), then PnP.

        Beyond the paper: between registrations the 3D points stay known, so
        every frame gets a pose from the model instead of from the GPS.
        """
        if self.track_gray is None or len(self.track_p2) < self.min_inliers:
            return None
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(self.track_gray, gray, self.track_p2.reshape(-1, 1, 2), None,
                                              winSize=(21, 21), maxLevel=3)
        ok = st.ravel() == 1
        if ok.sum() < self.min_inliers:
            return None
        p2, p3 = nxt.reshape(-1, 2)[ok], self.track_p3[ok]
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.ransac.max_error = 4.0
        est.ransac.random_seed = RANSAC_SEED
        r = pycolmap.estimate_and_refine_absolute_pose(p2.astype(float), p3, self.camera, est)
        if r is None or r["num_inliers"] < self.min_inliers:
            return None
        inl = np.asarray(r["inlier_mask"], bool)
        self.track_gray, self.track_p2, self.track_p3 = gray, p2[inl].astype(np.float32), p3[inl]
        pose = r["cam_from_world"]
        return pose.rotation.matrix(), pose.inverse().translation, int(r["num_inliers"])

    def pose(self, frame_i, gray, gps, heading_vec):
        """(R cam-from-world, C centre, method, inliers) of one frame; ``gps`` in the local frame."""
        due = self.last is None or self.since is None or frame_i - self.since >= self.every
        if due:
            self.counts["method1_tried"] += 1
            got = self.register(gray, gps, heading_vec)
            if got is not None:
                R, C, n = got
                self.offset = C - gps
                self.since = frame_i
                self.last = (R, C, self.ref.nearest(C, R.T[2], 1)[0])
                self.counts["method1"] += 1
                return R, C, "registered", n
            self.counts["method1_failed"] += 1
        if self.last is None:
            self.counts["no_pose"] += 1
            return None
        if self.tracking:
            got = self.track(gray)
            if got is not None:
                R, C, n = got
                self.offset = C - gps
                self.last = (R, C, self.ref.nearest(C, R.T[2], 1)[0])
                self.counts["tracked"] += 1
                if n < 0.3 * self.track_start:  # the followed points are running out: register next frame
                    self.since = None
                return R, C, "tracked", n
            self.counts["tracking_lost"] += 1
            self.track_gray = None
        R_prev, _, j_prev = self.last
        C = gps + self.offset
        j = self.ref.nearest(C, R_prev.T[2], 1)[0]
        # R_t = R_{t-1} R'^T_{t-1} R'_t: the reference images' relative rotation carried over
        R = R_prev @ self.ref.rotations[j_prev].T @ self.ref.rotations[j]
        self.last = (R, C, j)
        self.counts["method2"] += 1
        return R, C, "propagated", 0


def quiet_colmap():
    pycolmap.logging.minloglevel = 2
