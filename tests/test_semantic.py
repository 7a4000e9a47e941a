"""The semantic layer: labelled points, the T_D clustering rule, and signs against the world's truth."""

import numpy as np
import pytest
from conftest import assert_signs_found, copy_store

from mapstore.errors import BadInput
from mapstore.perception.tracking import DetectionTrack, shape_fits, track_detections
from mapstore.stages import build_map
from mapstore.store.store import Store


def test_kmeans_takes_the_smallest_k_with_every_radius_under_td():
    rng = np.random.default_rng(0)
    a = rng.normal([0, 0, 2], 0.3, (40, 3))
    b = rng.normal([5, 0, 2], 0.3, (40, 3))
    labels, centres = build_map.kmeans_td(np.vstack([a, b]), td=3.0)
    assert len(centres) == 2
    assert sorted(np.round(centres[:, 0]).tolist()) == [0.0, 5.0]
    # the same two signs with a T_D wider than their distance merge into one, as the paper reports
    _, centres = build_map.kmeans_td(np.vstack([a, b]), td=6.0)
    assert len(centres) == 1
    r = np.linalg.norm(np.vstack([a, b]) - centres[0], axis=1).max()
    assert r < 6.0


def test_kmeans_asked_for_two_signs_does_not_spend_a_cluster_on_a_stray_point():
    """Two keep-left signs 3.5 m apart (their boxes say two signs: min_k 2) and one point 25 m off along a
    ray: two clusters of the signs' points, not one of both and one of the stray point."""
    rng = np.random.default_rng(5)
    X = np.vstack([rng.normal([0, 0, 2], 0.2, (20, 3)), rng.normal([3.5, 0, 2], 0.2, (12, 3)), [[-25, 5, 3]]])
    labels, centres = build_map.kmeans_td(X, td=3.0, min_k=2)
    assert sorted(np.bincount(labels).tolist()) == [1, 32]        # without min_size: the signs stay one
    labels, centres = build_map.kmeans_td(X, td=3.0, min_k=2, min_size=3)
    big = np.sort(centres[np.bincount(labels) >= 3][:, 0])
    assert len(big) == 2 and np.allclose(big, [0.0, 3.5], atol=0.3)
    # one sign of 5 points and two stray points: no k gives two clusters of 3, so the paper's k stands
    X = np.vstack([rng.normal([0, 0, 2], 0.1, (5, 3)), [[10, 0, 2]], [[-10, 5, 2]]])
    labels, _ = build_map.kmeans_td(X, td=3.0, min_k=2, min_size=3)
    assert sorted(np.bincount(labels).tolist()) == [1, 1, 5]


def test_tracks_follow_boxes_of_one_class():
    dets = []
    for f in range(6):  # two signs of one type, side by side, both growing as the car nears
        dets.append(dict(frame_index=f, sign_class="s", box=(100 + 5 * f, 100, 120 + 6 * f, 120 + f)))
        dets.append(dict(frame_index=f, sign_class="s", box=(400 + 9 * f, 100, 420 + 10 * f, 120 + f)))
    dets.append(dict(frame_index=2, sign_class="t", box=(250, 100, 270, 120)))
    # a second box on the same object in one frame is a duplicate, not a second sign
    dup = dict(frame_index=3, sign_class="s", box=(112, 101, 130, 121), score=0.5)
    tracks = track_detections(dets + [dup], by_class=True)
    assert sorted(len(t.items) for t in tracks) == [1, 6, 6]
    assert {t.sign_class for t in tracks} == {"s", "t"}
    # without the class, a one-frame misreading joins its sign's track and is outvoted
    far = [dict(d, score=0.9) for d in dets if d["sign_class"] == "s" and d["box"][0] >= 400]
    far[3] = dict(far[3], sign_class="t", score=0.6)
    tracks = track_detections(far)
    assert len(tracks) == 1 and tracks[0].sign_class == "s" and len(tracks[0].items) == 6


def test_a_near_sign_sweeping_past_a_small_far_one_keeps_its_track():
    # boxes measured on a synthetic world in a turn: a keep-left sign (K) near the car sweeps 20-35 px a frame
    # to the left beside a small, far stop sign (S); each misses a frame. The nearest box alone swapped the
    # two tracks five times and split the keep-left sign in two
    seq = {369: [("K", (613, 136, 634, 154)), ("S", (606, 144, 614, 155))],
           370: [("K", (603, 135, 624, 153)), ("S", (592, 143, 603, 154))],
           371: [("K", (572, 135, 592, 152)), ("S", (558, 143, 568, 154))],
           372: [("K", (545, 134, 564, 152)), ("S", (528, 143, 538, 153))],
           373: [("K", (531, 134, 550, 152)), ("S", (510, 143, 520, 153))],
           374: [("K", (494, 135, 512, 152))], 375: [("S", (456, 144, 465, 154))],
           376: [("K", (453, 135, 472, 153)), ("S", (427, 145, 436, 155))],
           377: [("K", (428, 135, 447, 153))], 378: [("K", (418, 134, 438, 153))],
           379: [("K", (403, 134, 422, 153))], 380: [("K", (396, 132, 420, 156))]}
    dets = [dict(frame_index=f, sign_class=c, score=0.95, box=b) for f, seen in seq.items() for c, b in seen]
    tracks = track_detections(dets, max_gap=4)
    assert sorted((t.sign_class, len(t.items)) for t in tracks) == [("K", 11), ("S", 7)]
    assert all({d["sign_class"] for d in t.items} == {t.sign_class} for t in tracks)


def test_two_signs_of_one_class_keep_their_tracks_at_the_end_of_a_turn():
    # boxes measured on the small test world's second day (observe): two 30 limits 3.5 m apart, the near one
    # (N) sweeping left in a turn that ends at frame 94, the far one (F) small beside it. Cheapest pair
    # first, N's track, still moving at the turn's speed, took F's box at frame 94 and the tracks swapped
    N = {90: (529, 118, 560, 147), 91: (489, 119, 518, 148), 92: (461, 117, 492, 148), 93: (452, 115, 484, 146),
         94: (456, 112, 492, 148), 95: (464, 104, 508, 144), 96: (476, 96, 524, 140), 97: (488, 88, 544, 136),
         98: (508, 76, 572, 132), 99: (528, 64, 592, 128), 100: (556, 48, 632, 120)}
    F = {91: (467, 140, 490, 168), 92: (436, 141, 460, 164), 93: (424, 140, 448, 164), 94: (428, 132, 452, 160),
         95: (430, 136, 457, 163), 96: (432, 132, 464, 160), 97: (441, 129, 472, 160), 98: (444, 124, 484, 160),
         99: (456, 120, 496, 156), 100: (464, 116, 504, 156), 101: (472, 112, 528, 160), 102: (480, 104, 540, 160),
         103: (504, 100, 560, 164), 104: (524, 88, 592, 160), 105: (552, 76, 632, 156)}
    dets = [dict(frame_index=f, sign_class="s", score=0.97, box=b, sign=name)
            for name, boxes in (("N", N), ("F", F)) for f, b in boxes.items()]
    tracks = track_detections(dets, max_gap=4)
    assert sorted((len(t.items), {d["sign"] for d in t.items}.pop()) for t in tracks) == [(11, "N"), (15, "F")]
    assert all(len({d["sign"] for d in t.items}) == 1 for t in tracks)


def test_a_box_that_jumps_in_size_is_another_sign():
    """Boxes measured on the sample world's second day (observe): a far sign read as other-sign, 17 px, then
    the near no-stopping sign coming into view beside it at 140 px; a shared-path sign passing out of view
    and the BUS plate under the next sign, half its size. A car's own motion cannot double a box in a frame
    or halve it (tracking.MAX_GROWTH, MAX_SHRINK): each is its own track, not one sign localised between."""
    far = {95: (1162, 305, 1179, 322), 98: (1187, 301, 1205, 317), 99: (1201, 302, 1214, 315)}
    near = {101: (1039, 116, 1151, 249), 102: (1035, 58, 1177, 232), 103: (1197, 19, 1279, 208)}
    path = {438: (1188, 259, 1238, 307), 439: (1173, 259, 1220, 306), 440: (1097, 258, 1149, 307),
            441: (1062, 260, 1110, 306)}
    plate = {442: (983, 291, 1007, 314), 444: (887, 294, 910, 315), 445: (822, 292, 848, 316)}
    dets = [dict(frame_index=f, sign_class=c, score=0.8, box=b, sign=name)
            for name, c, boxes in (("far", "other-sign", far), ("near", "regulatory--no-stopping--g1", near),
                                   ("path", "regulatory--shared-path-pedestrians-and-bicycles--g1", path),
                                   ("plate", "complementary--buses--g1", plate)) for f, b in boxes.items()]
    tracks = track_detections(dets, max_gap=4)
    assert all(len({d["sign"] for d in t.items}) == 1 for t in tracks)
    whole = {t.items[0]["sign"]: len(t.items) for t in tracks if t.items[0]["sign"] != "plate"}
    assert whole == {"far": 3, "near": 3, "path": 4}, whole
    # a sign approached at 8 m/s: its box grows by a third a frame at 3 m and stays one track
    approach = [dict(frame_index=f, sign_class="s", box=(600, 200, 600 + w, 200 + w))
                for f, w in enumerate((20, 22, 25, 29, 35, 44, 58))]
    assert [len(t.items) for t in track_detections(approach)] == [7]


def test_a_banner_read_as_a_stop_sign_has_no_stop_signs_shape():
    # boxes measured on a synthetic world (640x360, day 2): a red shop banner on a facade at the image's left
    # edge, read as a stop sign in five frames, and the true stop sign of that world passing out at the right
    def track(cls, boxes):
        return DetectionTrack(cls, [dict(frame_index=k, box=b) for k, b in enumerate(boxes)])
    banner = [(56, 112, 84, 128), (0, 107, 23, 132), (0, 100, 84, 132), (0, 100, 68, 132), (4, 96, 80, 128)]
    stop = [(623, 96, 639, 132), (596, 92, 639, 144), (562, 96, 601, 131), (556, 92, 604, 140),
            (524, 92, 568, 140), (500, 92, 552, 140), (488, 84, 540, 132), (580, 24, 639, 112)]
    assert not shape_fits(track("regulatory--stop--g1", banner), 640, 360)
    assert shape_fits(track("regulatory--stop--g1", stop), 640, 360)
    # a triangle's box is wider than a disc's; a plate (complementary) or other-sign has no one shape
    tri = [(100, 100, 158, 150)] * 3                                      # 1.16 wide: a warning sign head on
    assert shape_fits(track("warning--roadworks--g1", tri), 640, 360)
    assert not shape_fits(track("warning--roadworks--g1", [(100, 100, 220, 150)] * 3), 640, 360)
    assert shape_fits(track("complementary--one-direction-right--g1", [(100, 100, 220, 150)] * 3), 640, 360)
    # cut by the border, a box tells nothing of the shape: with no other box, it is all there is
    assert not shape_fits(track("regulatory--stop--g1", [(0, 100, 84, 132)] * 3), 640, 360)


def test_build_map_finds_the_signs_of_the_world(mapped):
    path, r = mapped
    # the geo-registration inherits the GPS's slow bias (about 1.5 m); the signs' relative geometry is tighter
    assert_signs_found(r["truth"], recall=0.9, false=1, error_m=3.0)
    with Store.open(path) as s:
        signs = s.read("semantic_signs")
        temp = s.read("temporary_signs")
        pts = s.read("geometric_points")
        assert [v["command"] for v in s.versions()][-1] == "build-map"
    assert len(signs) == r["signs"] == len(temp)
    assert set(temp["status"]) == {"confirmed"}
    assert sorted(temp["semantic_feature_id"]) == sorted(signs["feature_id"])
    assert signs.geometry.has_z.all() and signs["date_detected"].notna().all()
    assert set(signs["method"]) <= {"points", "triangulated"}
    assert (signs.loc[signs["method"] == "points", "n_points"] >= 3).all()
    # every point is labelled, and the points of signs carry their type
    assert pts["semantic_class"].notna().all()
    assert set(pts["semantic_class"]) >= {"road", "building", "traffic-sign"}
    assert pts["sign_class"].dropna().isin(set(signs["sign_class"])).all()


def test_build_map_cli_writes_a_picture_and_one_version(mapped, small_world, tmp_path, run_cli):
    path = copy_store(mapped[0], tmp_path / "s")
    with Store.open(path) as s:
        head = s.head()
    png = tmp_path / "signs.png"
    r = run_cli("build-map", str(path), "--truth", str(small_world), "--png", str(png), "-q")
    assert r.exit_code == 0, r.output
    assert "signs found" in r.output and png.stat().st_size > 20_000
    with Store.open(path) as s:
        assert s.head() == head + 1
    r = run_cli("build-map", str(path), "--td", "0")
    assert r.exit_code == 2 and "--td" in r.output and "Traceback" not in r.output


def test_build_map_needs_a_model_and_segmentation(store_path, reconstructed, tmp_path):
    with Store.open(store_path, write=True) as s, pytest.raises(BadInput, match="reconstruct"):
        build_map.run(s)
    path = copy_store(reconstructed[0], tmp_path / "r")
    with Store.open(path, write=True) as s:
        head = s.head()
        with pytest.raises(BadInput, match="mapstore detect"):
            build_map.run(s)
        assert s.head() == head


def test_one_sign_seen_on_two_passes_is_one_sign_and_a_pair_side_by_side_stays_two():
    """A drive that comes back along a street sees a sign twice, in box groups no frame shares: one sign.
    Two signs of one class 2.5 m apart, seen in separate boxes of the same frames, stay two."""
    rng = np.random.default_rng(1)
    X = np.vstack([rng.normal([0, 0, 2], 0.2, (10, 3)), rng.normal([0.2, 0, 2], 0.2, (10, 3)),
                   rng.normal([2.5, 0, 2], 0.2, (10, 3))])
    votes = []
    for g, images in enumerate((("a1", "a2", "a3"), ("b1", "b2", "b3"), ("a1", "a2", "a3"))):
        for k, image in enumerate(images):
            fid = 10 * g + k
            votes += [(i, fid, "s", 0.9, image) for i in range(10 * g, 10 * g + 10)]
    signs = build_map.sign_clusters(X, votes, np.ones(len(X), bool), td=3.0, min_points=3, min_images=2)
    assert len(signs) == 2
    one = min(signs, key=lambda s: abs(s["centre"][0]))
    assert len(one["members"]) == 20 and one["n_images"] == 6 and abs(one["centre"][0] - 0.1) < 0.2
    # the same two passes further apart than the T_D rule allows stay two signs
    X[10:20, 0] += 9.0
    assert len(build_map.sign_clusters(X, votes, np.ones(len(X), bool), 3.0, 3, 2)) == 3


def test_points_scattered_off_a_sign_along_its_boxes_are_no_second_sign():
    """A box frames one sign. Points that K-means splits off a sign's group (scattered 6 m along the rays,
    as on seed 516's day 1) share every box with the sign, which holds more points in each: no sign of
    their own. The same points in boxes of their own are a second sign."""
    rng = np.random.default_rng(2)
    X = np.vstack([rng.normal([0, 0, 2], 0.2, (12, 3)), rng.normal([6, 0, 2], 0.2, (3, 3))])
    votes = []
    for k in range(6):
        votes += [(i, k, "s", 0.9, f"f{k}") for i in range(12)]
        votes += [(i, k, "s", 0.9, f"f{k}") for i in range(12, 15) if k in (2, 3, 4)]
    signs = build_map.sign_clusters(X, votes, np.ones(len(X), bool), td=3.0, min_points=3, min_images=2)
    assert len(signs) == 1 and abs(signs[0]["centre"][0]) < 0.3
    votes += [(i, 10 + k, "s", 0.9, f"f{k}") for i in range(12, 15) for k in (2, 3)]
    assert len(build_map.sign_clusters(X, votes, np.ones(len(X), bool), 3.0, 3, 2)) == 2


def test_two_signs_one_behind_the_other_are_two_though_their_far_boxes_overlap():
    """Two signs of one class 2.5 m apart along the line of sight: in the far frames their boxes overlap
    and share points (one group, within T_D), in the near frames they are boxes of their own: two signs.
    A duplicate box of one sign, sharing its points, makes no second sign."""
    rng = np.random.default_rng(3)
    X = np.vstack([rng.normal([0, 0, 2], 0.1, (8, 3)), rng.normal([0, 2.5, 2], 0.1, (8, 3))])
    votes = []
    for k in range(3):   # far: each box holds points of both signs
        votes += [(i, k, "s", 0.9, f"far{k}") for i in range(0, 12)]
        votes += [(i, 10 + k, "s", 0.9, f"far{k}") for i in range(4, 16)]
    for k in range(3):   # near: one box a sign
        votes += [(i, 20 + k, "s", 0.9, f"near{k}") for i in range(0, 8)]
        votes += [(i, 30 + k, "s", 0.9, f"near{k}") for i in range(8, 16)]
    signs = build_map.sign_clusters(X, votes, np.ones(len(X), bool), td=3.0, min_points=3, min_images=2)
    assert len(signs) == 2
    assert np.allclose(sorted(s["centre"][1] for s in signs), [0, 2.5], atol=0.3)
    one = [v for v in votes if v[0] < 8 and v[1] < 20] + [(i, 40, "s", 0.9, "far0") for i in range(8)]
    assert len(build_map.sign_clusters(X[:8], one, np.ones(8, bool), 3.0, 3, 2)) == 1


def test_a_group_no_frame_sees_with_a_sign_of_its_class_near_it_is_that_sign():
    """A group of 3 points 5 m along the road from a sign of its class, seen in 9 far frames none of which
    sees the sign (rays placed them metres off): that sign, not a second one. Seen in one frame with it, or
    beyond 2 T_D, it stays a sign of its own."""
    rng = np.random.default_rng(4)
    X = np.vstack([rng.normal([0, 0, 2], 0.1, (6, 3)), rng.normal([5.3, 0, 2.5], 0.3, (3, 3))])
    def votes_for(far_images):
        votes = [(i, k, "s", 0.9, f"near{k}") for k in range(12) for i in range(6)]
        return votes + [(i, 100 + k, "s", 0.9, image) for k, image in enumerate(far_images) for i in range(6, 9)]
    far = [f"far{k}" for k in range(9)]
    signs = build_map.sign_clusters(X, votes_for(far), np.ones(len(X), bool), td=3.0, min_points=3, min_images=2)
    assert len(signs) == 1 and signs[0]["n_images"] == 12 and abs(signs[0]["centre"][0]) < 0.3
    assert len(build_map.sign_clusters(X, votes_for(far[:8] + ["near0"]), np.ones(len(X), bool), 3.0, 3, 2)) == 2
    X[6:, 0] += 2.0
    assert len(build_map.sign_clusters(X, votes_for(far), np.ones(len(X), bool), 3.0, 3, 2)) == 2


def test_a_track_beside_a_point_sign_of_its_class_seen_with_it_is_a_sign_of_its_own():
    """A triangulated track 4 m from a point-cluster sign of its class is that sign unless an image saw both
    (two keep-left signs either side of an island); within T_D of any sign it is always that sign."""
    sign = dict(sign_class="regulatory--keep-left--g1", centre=np.zeros(3), images={"f1", "f2", "f3"})
    at = np.array([4.0, 0.0, 0.0])
    assert build_map._explained("regulatory--keep-left--g1", at, {"f7", "f8"}, [sign], td=3.0)
    assert not build_map._explained("regulatory--keep-left--g1", at, {"f3", "f4"}, [sign], td=3.0)
    assert not build_map._explained("regulatory--stop--g1", at, {"f7"}, [sign], td=3.0)
    assert build_map._explained("regulatory--stop--g1", at / 2, {"f3"}, [sign], td=3.0)
    assert not build_map._explained("regulatory--keep-left--g1", 2 * at, {"f7"}, [sign], td=3.0)


def test_an_other_sign_on_a_named_signs_face_is_that_sign_and_one_beside_it_stays():
    """A few points of a named sign whose boxes the classifier could not name in some frames group as an
    other-sign at the named sign's place (0.1 m off): no sign of its own. An other-sign a face away stays."""
    def sign(cls, x):
        return dict(sign_class=cls, centre=np.array([x, 0.0, 2.0]))
    signs = [sign("regulatory--roundabout--g1", 0.0), sign("other-sign", 0.1), sign("other-sign", 0.7),
             sign("regulatory--stop--g1", 5.0)]
    kept, dropped = build_map._named_first(signs)
    assert dropped == 1 and [s["centre"][0] for s in kept] == [0.0, 0.7, 5.0]
    alone, dropped = build_map._named_first([sign("other-sign", 0.0)])   # with no named sign, it stays
    assert dropped == 0 and len(alone) == 1


def test_an_other_sign_needs_the_images_of_an_observed_sign_and_a_named_one_its_min_images():
    """An unnamed group seen in 3 images (a board the classifier took for a sign of no known class) stays off
    the map; one seen in 5 stays on it, as do named signs of 2 images."""
    def sign(cls, n):
        return dict(sign_class=cls, centre=np.zeros(3), n_images=n)
    signs = [sign("other-sign", 3), sign("other-sign", 5), sign("regulatory--stop--g1", 2), sign("other-sign", 4)]
    kept, dropped = build_map._other_signs_seen_enough(signs)
    assert dropped == 2 and [(s["sign_class"], s["n_images"]) for s in kept] == [
        ("other-sign", 5), ("regulatory--stop--g1", 2)]
    from mapstore.stages.observe import ObserveOptions

    assert build_map.OTHER_SIGN_MIN_IMAGES == ObserveOptions().min_frames


def test_rays_of_forward_motion_place_a_far_sign_only_along_the_line_of_sight():
    # build-map keeps a triangulated track only when its rays place it within T_D (3 m): the case of a plate
    # 25 m ahead seen over 4 m of driving, beside a sign 9 m away seen over 16 m
    from mapstore.geometry.triangulation import triangulation_error
    cams = np.array([[0.0, n, 1.4] for n in np.linspace(0, 4, 5)])
    far = triangulation_error(np.array([2.0, 29.0, 2.0]), cams, np.ones(5, bool), focal=430.0, angle_sigma_deg=0.0)
    cams = np.array([[0.0, n, 1.4] for n in np.linspace(0, 16, 9)])
    near = triangulation_error(np.array([4.0, 20.0, 2.0]), cams, np.ones(9, bool), focal=430.0, angle_sigma_deg=0.0)
    assert far > 3.0 > 1.0 > near
