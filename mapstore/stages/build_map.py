"""``mapstore build-map``: the semantic layer from the labelled point cloud (step A.3, Algorithm 1).

Every 3D point of the geometric layer gets the class of highest average
segmentation probability over the pixels where its images see it (its COLMAP
track). Points of the traffic-sign class take their sign type from the
detection boxes that contain those pixels. The sign points are then grouped
by the boxes they share across frames (two signs of one type side by side
fall in different boxes, which K-means alone would merge), and each group is
clustered with K-means, k the smallest integer with every cluster radius
D_i < T_D. Each cluster centre is one sign.

The probability maps are read one frame at a time: memory grows with the
number of points, never with images x image size.
"""

import json
from collections import defaultdict

import numpy as np
from shapely.geometry import Point
from sklearn.cluster import KMeans

from mapstore.errors import BadInput
from mapstore.geometry.triangulation import triangulate, triangulation_error
from mapstore.perception.segmenter import box_support
from mapstore.perception.tracking import TRACK_MAX_GAP, shape_fits, track_detections
from mapstore.store.blobs import unpack_probs
from mapstore.store.colmap import load_model
from mapstore.taxonomy import OTHER_SIGN, SEG_CLASSES, SEG_SIGN, SIGN_COLORS


def kmeans_td(X, td, max_k=None, seed=0, min_k=1, min_size=1):
    """K-means with the smallest k (at least ``min_k``) whose every cluster radius (centre to furthest point)
    is under ``td``; with ``min_size``, the smallest such k that also has ``min_k`` clusters of at least
    ``min_size`` points, where one does within as many more clusters as the first k had smaller ones.

    Returns (labels, centres). The paper's Eq. 1: max_i D_i < T_D. ``min_size``: K-means asked for two
    clusters of two signs and one stray point far off gives the point a cluster and keeps the signs in one.
    """
    X = np.asarray(X, float)
    n = len(X)
    if n == 0:
        return np.zeros(0, int), np.zeros((0, X.shape[1] if X.ndim == 2 else 3))
    max_k = min(n, max_k or n)
    first, last_k = None, max_k
    for k in range(min(max(1, min_k), max_k), max_k + 1):
        if k > last_k:
            break
        if k == 1:
            labels, centres = np.zeros(n, int), X.mean(axis=0, keepdims=True)
        else:
            km = KMeans(n_clusters=k, n_init=4, random_state=seed).fit(X)
            labels, centres = km.labels_, km.cluster_centers_
        if np.linalg.norm(X - centres[labels], axis=1).max() >= td:
            continue
        big = int((np.bincount(labels, minlength=k) >= min_size).sum())
        if big >= min_k:
            return labels, centres
        if first is None:      # the paper's k; the stray points' clusters are tried away after it
            first, last_k = (labels, centres), k + (k - big) + (min_k - big)
    return first if first is not None else (labels, centres)


class _UnionFind:
    """Groups of sign points linked by a shared detection box (scipy's is for sparse graphs; this is 10 lines)."""

    def __init__(self, n):
        self.parent = np.arange(n)

    def find(self, a):
        while self.parent[a] != a:
            self.parent[a] = self.parent[self.parent[a]]
            a = self.parent[a]
        return a

    def union(self, a, b):
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[rb] = ra


def observations(rec):
    """Each registered image's triangulated keypoints: name -> (xy (m, 2), 3D point ids (m,), (width, height))."""
    out = {}
    for im in rec.images.values():
        if not im.has_pose:
            continue
        obs = [(pt.xy, pt.point3D_id) for pt in im.points2D if pt.has_point3D()]
        xy = np.array([o[0] for o in obs], float).reshape(-1, 2)
        out[im.name] = (xy, np.array([o[1] for o in obs], np.int64), (im.camera.width, im.camera.height))
    return out


def label_points(store, obs, point_ids, progress=None):
    """Average segmentation probabilities and detection votes over every point's observations.

    ``obs`` from :func:`observations`; ``point_ids`` sorted (n,). Returns a
    dict with ``mean_probs`` (n, C), ``n_obs`` (n,), and ``votes``: a list of
    (point index, detection id, class, score, image) for observations inside
    a box on a sign pixel.
    """
    prob_sum = np.zeros((len(point_ids), len(SEG_CLASSES)), np.float32)
    n_obs = np.zeros(len(point_ids), np.int32)
    dets = defaultdict(list)
    for row in store.stream("frame_detections", ["feature_id", "image", "sign_class", "score",
                                                 "box_x0", "box_y0", "box_x1", "box_y1", "sign_support"]):
        if row[1] in obs:
            dets[row[1]].append(row)
    n_seg = store.count("frame_segmentations")
    if not n_seg:
        raise BadInput(f"{store.path.name} has no segmentation yet; run mapstore detect --drive NAME first")
    votes = []
    support = {}
    seen = 0
    for k, (image, classes, blob) in enumerate(store.stream("frame_segmentations", ["image", "classes", "probs"])):
        if progress and k % 20 == 0:
            progress("label points", k, n_seg)
        if image not in obs:
            continue
        if json.loads(classes) != SEG_CLASSES:
            raise BadInput(f"the segmentation of {image} has other classes than this mapstore; run mapstore detect "
                           "again")
        seen += 1
        p = unpack_probs(blob)
        xy, pid, (width, height) = obs[image]
        if not len(pid):
            continue
        idx = np.searchsorted(point_ids, pid)
        u = np.clip((xy[:, 0] * p.shape[2] / width).astype(int), 0, p.shape[2] - 1)
        v = np.clip((xy[:, 1] * p.shape[1] / height).astype(int), 0, p.shape[1] - 1)
        vals = p[:, v, u].T
        np.add.at(prob_sum, idx, vals)
        np.add.at(n_obs, idx, 1)
        # the box intersected with the sign segment: a box pixel that the segmenter calls background
        # (the building behind a sign) gives no vote
        on_sign = vals.argmax(axis=1) == SEG_SIGN
        seg_sign = p.argmax(axis=0) == SEG_SIGN
        for fid, _, cls, score, x0, y0, x1, y1, stored in dets.get(image, ()):
            # detect's windowed gate where the segmenter has one, else the box's share of this map
            support[int(fid)] = stored if stored is not None else box_support(seg_sign, (x0, y0, x1, y1), width, height)
            inside = on_sign & (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
            for i in idx[inside]:
                votes.append((int(i), int(fid), cls, float(score), image))
    if progress:
        progress("label points", n_seg, n_seg)
    if not seen:
        raise BadInput("no segmented frame is a reference image of the model; run mapstore detect on the "
                       "reconstructed drive")
    mean = prob_sum / np.maximum(n_obs, 1)[:, None]
    return dict(mean_probs=mean, box_support=support, n_obs=n_obs, votes=votes, images_segmented=seen)


def sign_clusters(X, votes, is_sign, td, min_points, min_images):
    """Signs from the labelled points: box-linked groups, then K-means with the T_D rule.

    ``X`` (n, 3) local positions, ``votes`` from :func:`label_points`,
    ``is_sign`` (n,) bool. Returns a list of dicts (centre, class, members, ...).
    """
    score = defaultdict(lambda: defaultdict(float))
    for i, _, cls, s, _ in votes:
        if is_sign[i]:
            score[i][cls] += s
    point_class = {i: max(c.items(), key=lambda kv: kv[1])[0] for i, c in score.items()}
    members = sorted(point_class)
    if not members:
        return []
    pos = {p: k for k, p in enumerate(members)}
    uf = _UnionFind(len(members))
    by_box = defaultdict(list)
    for i, fid, cls, _, _ in votes:
        if i in pos and point_class[i] == cls:
            by_box[fid].append(pos[i])
    for ks in by_box.values():
        for k in ks[1:]:
            uf.union(ks[0], k)
    groups = defaultdict(list)
    for k, i in enumerate(members):
        groups[(point_class[i], uf.find(k))].append(i)
    images_of = defaultdict(set)
    score_of = defaultdict(list)
    for i, _, cls, s, image in votes:
        if i in pos:
            images_of[i].add(image)
            score_of[i].append((cls, s))
    signs = []
    apart = _signs_apart(groups, by_box, members, votes)
    for (cls, root), pts in sorted(groups.items(), key=lambda kv: (kv[0][0], min(kv[1]))):
        pts = np.array(pts)
        labels, centres = kmeans_td(X[pts], td, min_k=apart[(cls, root)], min_size=min_points)
        for c in range(len(centres)):
            m = pts[labels == c]
            imgs = set().union(*(images_of[i] for i in m))
            if len(m) < min_points or len(imgs) < min_images:
                continue
            all_votes = [v for i in m for v in score_of[i]]
            radius = float(np.linalg.norm(X[m] - centres[c], axis=1).max())
            signs.append(dict(sign_class=cls, centre=centres[c], members=m, n_images=len(imgs),
                              confidence=_confidence(all_votes, cls), radius=radius, images=imgs,
                              votes=all_votes))
    return _seen_apart(_merge_passes(X, _box_owners(signs, votes, min_images), td), td)


# the points a box must hold of a group to count as framing a sign of its own in that image
APART_MIN_POINTS = 2


def _signs_apart(groups, by_box, members, votes):
    """{group: the most boxes of its class one image has that share under half their points}.

    One box frames one sign. Two signs of one class a few metres apart along the line of sight overlap in
    the far frames, where their boxes share points and link the two into one group; T_D then keeps them in
    one cluster. Nearer, the same two are boxes that share few points: at least that many signs."""
    image_of = {fid: image for _, fid, _, _, image in votes}
    group_of = {i: key for key, pts in groups.items() for i in pts}
    held = defaultdict(lambda: defaultdict(list))
    for fid, ks in by_box.items():   # a box's points are one group's: they were joined by it
        if len(ks) >= APART_MIN_POINTS:
            held[group_of[members[ks[0]]]][image_of[fid]].append(set(ks))
    most = defaultdict(lambda: 1)
    for key, by_image in held.items():
        for sets in by_image.values():
            apart = []
            for ks in sorted(sets, key=len, reverse=True):   # a duplicate box of one sign shares most points
                if all(len(ks & c) < 0.5 * min(len(ks), len(c)) for c in apart):
                    apart.append(ks)
            most[key] = max(most[key], len(apart))
    return most


def _box_owners(signs, votes, min_images):
    """The signs that hold the most points of their class in boxes of at least ``min_images`` images.

    One box frames one sign. A box-linked group that K-means splits is one sign and a few points scattered
    off it along the rays (seen in two frames, metres off); in every box those few share with the sign, the
    sign has more points."""
    of = {}
    for k, sg in enumerate(signs):
        for i in sg["members"]:
            of[int(i)] = k
    count = defaultdict(lambda: defaultdict(int))
    image_of = {}
    for i, fid, cls, _, image in votes:
        k = of.get(i)
        if k is not None and signs[k]["sign_class"] == cls:
            count[fid][k] += 1
            image_of[fid] = image
    owned = defaultdict(set)
    for fid, by_sign in count.items():
        top = max(by_sign.values())
        for k, n in by_sign.items():
            if n == top:
                owned[k].add(image_of[fid])
    return [sg for k, sg in enumerate(signs) if len(owned[k]) >= min_images]


def _confidence(votes, cls):
    """A sign's confidence from its points' (class, score) votes: the share of the score that names its class,
    times the mean score of those votes."""
    mine = [v for c, v in votes if c == cls]
    return float(sum(mine) / max(sum(v for _, v in votes), 1e-9) * np.mean(mine))


def _seen_apart(signs, td):
    """The signs without the groups that a group of their class with more images explains: within 2 T_D of
    it and seen in none of its images. Two signs of one class that near are in view together (the camera
    sees tens of metres ahead); two groups that never are, are one sign whose far rays placed some points
    metres off along the line of sight. The triangulated path holds its tracks to the same rule."""
    keep = []
    for s in sorted(signs, key=lambda s: -s["n_images"]):
        if not any(_apart_twin(s["sign_class"], s["centre"], s["images"], k, td) for k in keep):
            keep.append(s)
    kept = {id(s) for s in keep}
    return [s for s in signs if id(s) in kept]


def _apart_twin(sign_class, xyz, images, sign, td):
    """Whether ``sign`` is of ``sign_class``, within 2 T_D of ``xyz`` and seen in none of ``images``: the same
    sign, as two signs of one class that near are seen together (a pair either side of an island)."""
    return (sign["sign_class"] == sign_class and not images & sign["images"]
            and np.linalg.norm(sign["centre"] - xyz) < 2 * td)


def _merge_passes(X, signs, td):
    """One sign seen on two passes (a drive that comes back along a street) gives two box-linked groups at one
    place: merge groups of one class whose points together keep the T_D rule and that no image saw both of
    (two signs side by side are seen, in separate boxes, in the same frames)."""
    out = []
    for s in sorted(signs, key=lambda s: -len(s["members"])):
        for m in out:
            if m["sign_class"] != s["sign_class"] or m["images"] & s["images"]:
                continue
            members = np.concatenate([m["members"], s["members"]])
            centre = X[members].mean(axis=0)
            radius = float(np.linalg.norm(X[members] - centre, axis=1).max())
            if radius < td:
                votes = m["votes"] + s["votes"]
                m.update(centre=centre, members=members, radius=radius, images=m["images"] | s["images"],
                         n_images=len(m["images"] | s["images"]), votes=votes,
                         confidence=_confidence(votes, m["sign_class"]))
                break
        else:
            out.append(s)
    return out


# the smallest traffic sign face (a complementary plate, a delineator's width) is about 0.3 m and more; a
# track whose boxes at its triangulated depth would be smaller is a wrong triangulation or no sign
MIN_SIGN_SIZE_M = 0.3


# A triangulated track must also land within T_D, look its size and be detected where it should be seen
# (below), so its segmenter gate can be lower than observe's MIN_BOX_SUPPORT: below the true signs the
# synthetic segmenter sees poorly (yield signs) and above the false ones, on dev worlds 502-516.
TRIANGULATED_MIN_SUPPORT = 0.08


def triangulated_signs(store, rec, signs, td, min_images, supports, max_range_m=40.0,
                       min_support=TRIANGULATED_MIN_SUPPORT):
    """Signs the detector tracks across reference frames but no point cluster explains: triangulate their boxes.

    A sign of plain colour can give SfM almost no keypoints on its face, so
    the labelled point cloud misses it although every frame sees it. Its
    detection track, triangulated with the reference poses, places it; it
    counts only when its rays place it within T_D, the segmenter agrees
    that its boxes hold a sign and no
    point-cluster sign lies within T_D of it (of its class: 2 T_D), which
    would make it a class confusion or a duplicate.
    """
    images = {im.name: im for im in rec.images.values() if im.has_pose}
    dets = [dict(frame_index=r[0], image=r[1], sign_class=r[2], score=r[3], box=r[4:8], fid=r[8])
            for r in store.stream("frame_detections", ["frame_index", "image", "sign_class", "score",
                                                       "box_x0", "box_y0", "box_x1", "box_y1", "feature_id"])
            if r[1] in images]
    by_image = defaultdict(list)
    for d in dets:
        by_image[d["image"]].append(d)
    out = []
    for t in track_detections(dets, max_gap=TRACK_MAX_GAP):
        if len(t.items) < max(min_images, 3):
            continue
        # far boxes are a cell or two of the probability map, so ask for agreement in the nearest few frames
        support = float(np.mean(sorted(supports.get(d["fid"], 0.0) for d in t.items)[-3:]))
        if support < min_support:
            continue
        ims = [images[d["image"]] for d in t.items]
        if not shape_fits(t, ims[0].camera.width, ims[0].camera.height):   # wider than the class's face
            continue
        pts = [((d["box"][0] + d["box"][2]) / 2, (d["box"][1] + d["box"][3]) / 2) for d in t.items]
        r = triangulate(pts, [im.cam_from_world() for im in ims], [im.camera for im in ims])
        if r is None or r[1].sum() < max(min_images, 3):
            continue
        xyz, inl = r
        centres = np.array([im.projection_center() for im in ims])
        if np.median(np.linalg.norm(centres[inl] - xyz, axis=1)) > max_range_m:
            continue
        # rays with too little parallax (a far sign seen over a few metres of forward motion) place it only
        # along the line of sight: metres off, a second sign of a mapped one. The bundle-adjusted poses are
        # exact next to the boxes' pixels, so the pixel error alone decides
        if triangulation_error(xyz, centres, inl, focal=ims[0].camera.mean_focal_length(), angle_sigma_deg=0.0) > td:
            continue
        seen_in = {d["image"] for d in t.items}
        if _explained(t.sign_class, xyz, seen_in, signs + out, td):
            continue
        size = _size(t.items, ims, xyz)
        if size[0] < MIN_SIGN_SIZE_M:     # boxes that small at that depth are no sign: a wrong triangulation
            continue
        facing = (centres[inl] - xyz).mean(axis=0)
        facing /= max(np.linalg.norm(facing), 1e-9)
        seen, hit = _reprojection_support(xyz, t.sign_class, images, by_image, facing, size=size)
        if seen < 3 or hit < 0.5 * seen:
            continue
        scores = [d["score"] for d in t.items]
        out.append(dict(sign_class=t.sign_class, centre=xyz, members=np.zeros(0, int), n_images=int(inl.sum()),
                        confidence=float(np.mean(scores)) * float(inl.mean()), radius=0.0, method="triangulated",
                        images=seen_in))
    return out


def _explained(sign_class, xyz, images, signs, td):
    """Whether a sign of ``signs`` explains a triangulated track at ``xyz`` seen in ``images``: one within T_D
    (a class confusion or a duplicate), or one of its class within 2 T_D that no image saw with it (two
    signs side by side, a pair of delineators either side of an island, are seen in the same images)."""
    return any(np.linalg.norm(s["centre"] - xyz) < td or _apart_twin(sign_class, xyz, images, s, td) for s in signs)


def _size(items, ims, xyz):
    """The sign's size in metres (its boxes' median, scaled by depth) and the smallest box (px) that found it."""
    sizes, px = [], []
    for d, im in zip(items, ims):
        x0, y0, x1, y1 = d["box"]
        s = max(x1 - x0, y1 - y0)
        pose = im.cam_from_world()
        z = (pose.rotation.matrix() @ xyz + pose.translation)[2]
        sizes.append(s * z / im.camera.mean_focal_length())
        px.append(s)
    return float(np.median(sizes)), float(min(px))


def _reprojection_support(xyz, cls, images, by_image, facing, max_range_m=25.0, size=None):
    """In how many reference images the point should be seen (in front, in frame, in range, from the side its
    track saw it: a sign has a face and a back), and in how many of those a detection of its class covers it.
    A real sign is detected in most frames that see its face near. ``size`` (metres, px): a frame where the
    sign would look smaller than the smallest box that found it does not count; a small sign (a delineator)
    is found only near, and a 25 m range alone would count its far frames as misses."""
    seen = hit = 0
    for name, im in images.items():
        ray = im.projection_center() - xyz
        if ray @ facing < 0.5 * np.linalg.norm(ray):   # more than 60 degrees off the track's side
            continue
        pose = im.cam_from_world()
        xc = pose.rotation.matrix() @ xyz + pose.translation
        if not 1.0 < xc[2] < max_range_m:
            continue
        uv = im.camera.img_from_cam(xc)
        if uv is None or not (0 <= uv[0] < im.camera.width and 0 <= uv[1] < im.camera.height):
            continue
        if size is not None and size[0] * im.camera.mean_focal_length() / xc[2] < size[1]:
            continue
        seen += 1
        for d in by_image.get(name, ()):
            x0, y0, x1, y1 = d["box"]
            m = 0.5 * max(x1 - x0, y1 - y0)
            if d["sign_class"] == cls and x0 - m <= uv[0] <= x1 + m and y0 - m <= uv[1] <= y1 + m:
                hit += 1
                break
    return seen, hit


# An other-sign is a group whose boxes the classifier took for a sign but could not name: a class it never
# learned, or a poster, a shop logo or a board, which look like signs to it. A named sign needs min_images images; an
# unnamed one the frames the real-time layer asks of any sign it maps (observe's min_frames): a passing look
# at a board does not put a sign on the map.
OTHER_SIGN_MIN_IMAGES = 5


def _other_signs_seen_enough(signs, min_images=OTHER_SIGN_MIN_IMAGES):
    """The signs without the other-sign groups seen in fewer than ``min_images`` images, and how many went."""
    keep = [s for s in signs if s["sign_class"] != OTHER_SIGN or s["n_images"] >= min_images]
    return keep, len(signs) - len(keep)


def _named_first(signs, min_gap_m=MIN_SIGN_SIZE_M):
    """The signs without the other-sign groups whose centre is within ``min_gap_m`` of a sign of a named class,
    and how many went. Two faces' centres are never nearer than the smallest face: such a group is the named
    sign's face, which the classifier could not name in a few frames, not a sign of its own."""
    named = np.array([s["centre"] for s in signs if s["sign_class"] != OTHER_SIGN]).reshape(-1, 3)
    keep = [s for s in signs if s["sign_class"] != OTHER_SIGN or not len(named)
            or np.linalg.norm(named - s["centre"], axis=1).min() >= min_gap_m]
    return keep, len(signs) - len(keep)


def run(store, td=3.0, min_points=3, min_images=2, force=False, progress=None):
    """Build the semantic layer (and its copy in the temporary layer) as one version; returns the report."""
    if td <= 0:
        raise BadInput("--td must be a positive distance in metres")
    if min_points < 1 or min_images < 1:
        raise BadInput("--min-points and --min-images must be at least 1")
    if store.count("changes") and not force:
        raise BadInput("the map already has change events; build-map would start it anew and drop them from the "
                       "temporary layer. Pass --force to rebuild anyway")
    edited = store.edited_features("semantic_signs")
    if edited and not force:
        raise BadInput(f"{len(edited)} sign(s) of the map were edited by hand (feature ids "
                       f"{', '.join(map(str, sorted(edited)[:10]))}{' ...' if len(edited) > 10 else ''}); build-map "
                       f"would replace them with signs from the drive. Pass --force to rebuild anyway (the edits "
                       f"stay in the history: mapstore diff)")
    rec, frame, model = load_model(store)
    pids = np.array(sorted(rec.points3D.keys()), np.int64)
    lab = label_points(store, observations(rec), pids, progress)
    X = np.array([rec.points3D[int(p)].xyz for p in pids]).reshape(-1, 3)
    cls_idx = lab["mean_probs"].argmax(axis=1)
    observed = lab["n_obs"] > 0
    is_sign = (cls_idx == SEG_SIGN) & observed
    signs = sign_clusters(X, lab["votes"], is_sign, td, min_points, min_images)
    for s in signs:
        s["method"] = "points"
    signs += triangulated_signs(store, rec, signs, td, min_images, lab["box_support"])
    signs, unnamed = _named_first(signs)
    signs, unseen = _other_signs_seen_enough(signs, max(min_images, OTHER_SIGN_MIN_IMAGES))

    drives = json.loads(model["drives"])
    starts = [r["start_time"] for r in store.rows("drives") if r["drive"] in drives and r["start_time"]]
    date = min(starts)[:10] if starts else None
    vehicles = {r["drive"]: r["vehicle"] for r in store.rows("drives")}

    sign_rows = []
    for s in signs:
        lon, lat, h = frame.to_wgs84(*s["centre"])
        sign_rows.append(dict(geometry=Point(float(lon), float(lat), float(h)), sign_class=s["sign_class"],
                              color=SIGN_COLORS.get(s["sign_class"], "unknown"), date_detected=date,
                              confidence=round(s["confidence"], 4), evidence_count=s["n_images"],
                              n_points=len(s["members"]), n_images=s["n_images"], source="build-map",
                              method=s["method"]))
    points = store.read("geometric_points")
    classes = np.array(SEG_CLASSES, dtype=object)[cls_idx]
    pos = {int(p): k for k, p in enumerate(pids)}
    k_of = points["feature_id"].map(pos)
    have = k_of.notna().to_numpy()
    kk = k_of.fillna(0).astype(int).to_numpy()
    points["semantic_class"] = np.where(have & observed[kk], classes[kk], None)
    vote_class = {}
    for s in signs:
        for i in s["members"]:
            vote_class[i] = s["sign_class"]
    points["sign_class"] = [vote_class.get(int(k)) if h else None for k, h in zip(kk, have)]
    counts = defaultdict(int)
    for r in sign_rows:
        counts[r["sign_class"]] += 1
    report = dict(td=td, min_points=min_points, min_images=min_images, points=len(pids),
                  points_observed=int(observed.sum()), images_segmented=lab["images_segmented"],
                  sign_points=int(is_sign.sum()), sign_points_typed=int(sum(len(s["members"]) for s in signs)),
                  signs=len(sign_rows), per_class=dict(sorted(counts.items())), other_signs_on_named=unnamed,
                  other_signs_seen_too_little=unseen,
                  point_classes={c: int((classes[observed] == c).sum()) for c in SEG_CLASSES})
    if edited:
        report["warnings"] = [f"build-map --force dropped {len(edited)} sign(s) edited by hand (feature ids "
                              f"{', '.join(map(str, sorted(edited)))}); their edits stay in the history "
                              f"(mapstore diff --since {min(edited.values()) - 1})"]
    params = dict(td=td, min_points=min_points, min_images=min_images, force=force)
    with store.stage("build-map", params) as w:
        w.update("geometric_points", points.drop(columns=[c for c in ("fid",) if c in points.columns]))
        ids = w.replace_all("semantic_signs", sign_rows)
        w.remove_where("sign_observations", "1")   # they refined the signs of the map this one replaces
        w.replace_all("temporary_signs", [dict(
            geometry=r["geometry"], sign_class=r["sign_class"], status="confirmed", semantic_feature_id=fid,
            evidence_count=r["evidence_count"], n_vehicles=len({vehicles.get(d) for d in drives}), n_days=1,
            first_seen=date, last_seen=date) for r, fid in zip(sign_rows, ids)])
        w.report = report
    return report
