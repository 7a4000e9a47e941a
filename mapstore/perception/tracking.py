"""Detections tracked across frames by box continuity (one sign, many frames).
"""

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from mapstore.taxonomy import face_aspect


@dataclass
class DetectionTrack:
    """Detections of one sign in consecutive frames (same class, boxes that follow each other)."""

    sign_class: str
    items: list = field(default_factory=list)   # dicts with frame_index, box, score (and anything else)

    @property
    def last(self):
        return self.items[-1]


def _centre(box):
    return np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])


def _size(box):
    return max(box[2] - box[0], box[3] - box[1])


def _distinct(dets):
    """One detection an object in a frame: a box whose centre lies in a better-scored box is its duplicate."""
    keep = []
    for d in sorted(dets, key=lambda d: -d.get("score", 1.0)):
        c = _centre(d["box"])
        if not any(k["box"][0] <= c[0] <= k["box"][2] and k["box"][1] <= c[1] <= k["box"][3] for k in keep):
            keep.append(d)
    return keep


# a sign's track may miss this many frames (a missed detection, a passing car) and go on
TRACK_MAX_GAP = 4
# a track is a sign when its best three boxes are at least this much sign by the segmenter
MIN_BOX_SUPPORT = 0.15


# a track's boxes may be at most this much wider than its class's face: detector boxes are loose, but a red
# shop banner read as a stop sign is far wider (the real signs of GTSDB are tested against it)
SHAPE_SLACK = 1.5

# association cost: a box size's change and a class change weigh as much as this many box sizes of motion
SIZE_COST = 1.0     # per unit of |log size ratio|: a sign's box grows smoothly, a box twice the size is another sign
CLASS_COST = 0.5    # another class costs half a box size: a far sign's misreading still joins its track

# A camera driving past a sign sees its box grow as the distance d falls by v / fps a frame: twice the size
# in one frame only within 2 v / fps of it (1.6 m at 8 m/s and 10 frames/s), where it is out of view; so
# growth is bounded per frame between the boxes. It shrinks only as the box is cut at the frame's edge
# (which leaves its larger side) or the car backs away, however many frames lie between. A box beyond
# these bounds is another sign: a far sign's track must not take the near sign that comes into view
# beside it, nor a sign's track the plate under the next one.
MAX_GROWTH = 2.0
MAX_SHRINK = 1.5


def _predicted(t, f):
    """Where track ``t``'s box centre should be in frame ``f``: its mean image velocity over its last four boxes
    (a sign near the car sweeps 20-30 px a frame in a turn, more than the gap to a neighbour's box; one box's
    jitter would throw a two-box velocity off)."""
    c = _centre(t.last["box"])
    first = t.items[max(0, len(t.items) - 4)]
    df = t.last["frame_index"] - first["frame_index"]
    if df <= 0:
        return c
    return c + (c - _centre(first["box"])) / df * (f - t.last["frame_index"])


def track_detections(dets, max_gap=3, reach=1.5, min_px=20.0, by_class=False):
    """Group detections into tracks: in frame order, each frame's detections assigned to the open tracks
    at the least total cost (the Hungarian method, scipy's ``linear_sum_assignment``).

    ``dets``: dicts with ``frame_index``, ``sign_class``, ``score``, ``box``
    (x0, y0, x1, y1). A detection may join a track whose last box (at most
    ``max_gap`` frames back) is near: its centre less than ``reach`` box sizes
    plus ``min_px`` from that box or from where the track's motion puts it
    (boxes of near signs move fast). A pair's cost is the box's distance from
    where the track's motion puts it, in box sizes, plus the change of box
    size and of class (SIZE_COST, CLASS_COST), so that a sign passing a
    smaller one of another type keeps its own track. As many pairs in reach
    are made as can be, at the least total cost.
    The frame's pairs are chosen together, not cheapest first: two signs of one type side by side at the
    end of a turn swap tracks when the near sign's track, still moving at the turn's speed, takes the far
    sign's box as its cheapest pair.
    Association needs no class agreement unless ``by_class``: a far sign read
    as no-parking in one frame and no-stopping in the next is one sign, and
    its track takes the class with the highest summed score.
    """
    tracks, open_ = [], []
    by_frame = {}
    for d in dets:
        by_frame.setdefault(d["frame_index"], []).append(d)
    for f in sorted(by_frame):
        here = _distinct(by_frame[f])
        open_ = [t for t in open_ if f - t.last["frame_index"] <= max_gap]
        cost = np.full((len(here), len(open_)), np.inf)
        for i, d in enumerate(here):
            c = _centre(d["box"])
            for j, t in enumerate(open_):
                if by_class and t.sign_class != d["sign_class"]:
                    continue
                gap = f - t.last["frame_index"]
                grown = max(_size(d["box"]), 1.0) / max(_size(t.last["box"]), 1.0)
                if not 1 / MAX_SHRINK <= grown <= MAX_GROWTH ** gap:
                    continue
                size = max(_size(d["box"]), _size(t.last["box"]))
                ahead = np.linalg.norm(c - _predicted(t, f))
                if min(ahead, np.linalg.norm(c - _centre(t.last["box"]))) < reach * size + min_px:
                    ratio = abs(np.log(max(_size(d["box"]), 1.0) / max(_size(t.last["box"]), 1.0)))
                    cost[i, j] = (ahead / size + SIZE_COST * ratio
                                  + CLASS_COST * (d["sign_class"] != t.last["sign_class"]))
        used_d = set()
        if np.isfinite(cost).any():
            # pairs out of reach cost more than any set of pairs in reach: as many joins as can be, then the
            # cheapest of those; an out-of-reach pair the method still pairs is dropped
            big = 1.0 + len(here) * cost[np.isfinite(cost)].max()
            for i, j in zip(*linear_sum_assignment(np.where(np.isfinite(cost), cost, big))):
                if np.isfinite(cost[i, j]):
                    open_[j].items.append(here[i])
                    used_d.add(i)
        for i, d in enumerate(here):
            if i not in used_d:
                t = DetectionTrack(d["sign_class"], [d])
                tracks.append(t)
                open_.append(t)
    for t in tracks:
        votes = {}
        for d in t.items:
            votes[d["sign_class"]] = votes.get(d["sign_class"], 0.0) + d.get("score", 1.0)
        t.sign_class = max(votes.items(), key=lambda kv: kv[1])[0]
        t.class_share = votes[t.sign_class] / sum(votes.values())
    return tracks


def shape_fits(track, width, height):
    """Whether a track's boxes have its class's shape: their median width over height at most SHAPE_SLACK
    times its face's (:func:`mapstore.taxonomy.face_aspect`). Boxes the image's border cuts are left out
    (there is no telling their shape) unless no other is left; a class of no one shape always fits."""
    face = face_aspect(track.sign_class)
    if face is None:
        return True
    boxes = [d["box"] for d in track.items]
    inner = [b for b in boxes if b[0] > 1 and b[1] > 1 and b[2] < width - 2 and b[3] < height - 2] or boxes
    return float(np.median([(b[2] - b[0]) / max(b[3] - b[1], 1.0) for b in inner])) <= SHAPE_SLACK * face
