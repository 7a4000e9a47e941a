"""The real-time layer: poses of a later drive, the 3D localization network, and tracked sign observations."""

import json

import numpy as np
import pytest
from conftest import assert_signs_found, copy_store

from mapstore.errors import BadInput
from mapstore.evaluation import signs as eval_signs
from mapstore.geo import lon_lat_h
from mapstore.perception import localizer
from mapstore.stages import observe as observe_stage
from mapstore.store.store import Store
from mapstore.taxonomy import OTHER_SIGN


def test_localizer_is_trained_on_the_store_and_stored_safely(observed):
    path, _, card = observed
    assert card["channels"] == ["lateral", "height", "depth"]
    assert card["training"]["held_out"] > 0 and set(card["frozen"]) >= {"e1", "e2", "e3", "e4"}
    rows = {r["range"]: r for r in card["evaluation"]}
    assert rows["0-10 m"]["n"] > 100 and rows["10-25 m"]["n"] > 100
    # relative depth error on held-out reference images (the paper's BTS table is in the same units)
    assert rows["0-10 m"]["depth_rel"] < 0.3 and rows["10-25 m"]["depth_rel"] < 0.3
    assert rows["10-25 m"]["lateral_rel"] < 0.2
    with Store.open(path) as s:
        net, stored = localizer.load(s)
        assert stored["evaluation"] == card["evaluation"]
        x, y, m, names = localizer.training_set(s)
        _, te = localizer.split(names)
        # the stored weights reproduce the recorded table
        again = localizer.evaluate(net, x[te], y[te], m[te])
        assert np.isclose(again[1]["depth_abs_m"], rows["10-25 m"]["depth_abs_m"], rtol=1e-4)


def test_training_from_the_frozen_stages_features_is_training_from_the_frames():
    """The localizer trains its unfrozen stages on the frozen ones' features, computed once: the same outputs
    and gradients as the whole net run on the frames, and no cache past its byte budget."""
    import torch

    torch.manual_seed(0)
    net = localizer.LocNet().eval()
    x = np.random.default_rng(0).integers(0, 256, (3, 180, 320, 3), dtype=np.uint8)
    feats = localizer.frozen_features(net, x)
    whole = net(localizer.to_tensor(x))
    split = net.head_of(net.trunk_end(*feats))
    assert torch.allclose(whole, split, rtol=1e-4, atol=1e-4)
    whole.sum().backward()
    g_whole = net.d1[0].weight.grad.clone()
    net.zero_grad()
    split.sum().backward()
    assert torch.allclose(g_whole, net.d1[0].weight.grad, rtol=1e-3, atol=1e-3)
    assert localizer.frozen_features(net, x, max_bytes=1000) is None
    net.train()
    localizer.frozen_features(net, x[:1])
    assert net.training   # left in the mode it was in


def test_corrupt_stored_weights_are_a_clear_error(observed, tmp_path):
    path = copy_store(observed[0], tmp_path / "c")
    with Store.open(path, write=True) as s:
        with s.stage("test-corrupt", {}) as w:
            w.remove_where("store_models", "1")
            w.add("store_models", [dict(name="localizer", weights=b"not safetensors", card="{}")])
        with pytest.raises(BadInput, match="not readable"):
            localizer.load(s)


def test_poses_of_the_later_drive(observed, small_world):
    _, r, _ = observed
    assert r["frames_posed"] == r["frames"]
    c = r["pose_counts"]
    assert c["method1"] >= r["frames"] // 10 - 3
    pose = r["truth"]["pose"]
    assert pose["registered"]["position_error_median_m"] < 3.0       # paper: 7.79 m and 6.22 m
    assert pose["registered"]["orientation_error_median_deg"] < 3.0  # paper: 6.18 degrees
    # the second camera's focal length is found while registering (it differs from the first drive's)
    cams = json.loads((small_world / "world.json").read_text())["cameras"]
    f1, f2 = cams["day1"]["fx"], cams["day2"]["fx"]
    assert abs(r["focal_px"] - f2) / f2 < 0.03 and abs(r["focal_px"] - f1) > abs(r["focal_px"] - f2), (r["focal_px"],
                                                                                                       f1, f2)


def test_signs_observed_against_truth(observed):
    path, r, _ = observed
    assert_signs_found(r["truth"]["signs"], recall=0.75, false=1, error_m=3.0)
    with Store.open(path) as s:
        obs = s.read("realtime_observations")
        det = s.read("realtime_detections")
        assert s.versions()[-1]["command"] == "observe"
    assert len(obs) == r["signs"] and (obs["drive"] == "day2").all()
    assert set(obs["method"]) <= {"localizer", "triangulated"}
    assert (obs["n_frames"] >= 5).all() and obs["expected_error_m"].notna().all()
    assert (obs.loc[obs["sign_class"] == OTHER_SIGN, "n_frames"] >= 10).all()
    assert observe_stage.frames_needed(OTHER_SIGN, 5) == 10
    assert observe_stage.frames_needed("regulatory--stop--g1", 5) == 5
    assert len(det) == r["detections"]
    assert set(det["pose_method"]) <= {"registered", "tracked", "propagated"}
    linked = det["observation_id"].dropna().astype(int)
    assert set(linked) == set(obs["feature_id"])


def test_paper_method_two_alone(observed, tmp_path):
    """Without KLT tracking, frames between registrations get the paper's GPS + propagated orientation."""
    path = copy_store(observed[0], tmp_path / "m2")
    with Store.open(path, write=True) as s:
        r = observe_stage.run(s, "day2", observe_stage.ObserveOptions(tracking=False, every=10))
    assert r["pose_counts"].get("tracked", 0) == 0
    assert r["pose_counts"]["method2"] > r["pose_counts"]["method1"]


def test_observe_on_dask_matches_the_local_run(observed, small_world, tmp_path):
    """Runs of frames as Dask tasks on a local cluster: each run registers anew, the signs come out the same."""
    path, local, _ = observed
    path = copy_store(path, tmp_path / "dask")
    with Store.open(path, write=True) as s:
        products = {}
        r = observe_stage.run(s, "day2", observe_stage.ObserveOptions(engine="dask", run_frames=60), products=products)
        r["truth"] = eval_signs.observed(products, small_world, "day2")
        assert s.versions()[-1]["params"]["engine"] == "dask"
        obs = s.read("realtime_observations")
    assert r["runs"] == -(-r["frames"] // 60) and r["engine"] == "dask"
    assert r["pose_counts"]["method1"] >= r["runs"]
    assert abs(r["frames_posed"] - local["frames_posed"]) <= 2
    # each run registers anew, so the poses differ by centimetres; the signs are the same (the world's two
    # 30 limits 3.5 m apart stay two: one image shows them apart)
    assert r["signs"] == local["signs"] and r["signs"] == len(obs)
    a, b = r["truth"]["signs"], local["truth"]["signs"]
    assert a["found"] == b["found"] and a["false"] == b["false"]
    # and the same error: a dask run once put one of the two 30 limits 3.8 m off (median 1.01 m against 0.42)
    # on frames that agreed within 0.1 m; the tracker, cheapest pair first, had swapped the two signs' tracks
    # at the end of a turn, and which of them the triangulation kept flipped. Its frames' pairs are now
    # chosen together (test_two_signs_of_one_class_keep_their_tracks_at_the_end_of_a_turn)
    assert abs(a["error_median_m"] - b["error_median_m"]) < 0.5


def test_observe_bad_inputs(observed, mapped, tmp_path, run_cli):
    path = copy_store(observed[0], tmp_path / "b")
    r = run_cli("observe", str(path), "--drive", "nope", "-q")
    assert r.exit_code == 8 and "no drive 'nope'" in r.output and "Traceback" not in r.output
    r = run_cli("observe", str(path), "--drive", "day2", "--register-every", "0")
    assert r.exit_code == 2
    r = run_cli("observe", str(path), "--drive", "day2", "--engine", "dask", "--run-frames", "10", "-q")
    assert r.exit_code == 8 and "--run-frames" in r.output and "Traceback" not in r.output
    fresh = copy_store(mapped[0], tmp_path / "nol")
    with Store.open(fresh) as s:
        head = s.head()
    r = run_cli("observe", str(fresh), "--drive", "day1", "-q")
    assert r.exit_code == 8 and "train localizer" in r.output
    with Store.open(fresh) as s:
        assert s.head() == head


def test_registration_on_a_scaled_frame_finds_the_same_pose(observed):
    """Registration finds SIFT on a smaller copy of the frame (quicker) and scales the keypoints back:
    the pose agrees with the full frame's to a few centimetres and a fraction of a degree."""
    import cv2

    from mapstore.geometry.registration import PoseEstimator, Reference
    from mapstore.io import frames as frames_mod

    path, _, _ = observed
    with Store.open(path) as s:
        ref = Reference(s)
        frames = frames_mod.read(s, "day2")
        gps = np.column_stack(ref.frame.to_local(*lon_lat_h(frames.geometry)))
        poses = {}
        for width in (None, 320):   # the small world's frames are 640 wide: half of them
            poser = PoseEstimator(ref, 640, 360, tracking=False, register_width=width)
            assert poser.register_scale == (1.0 if width is None else 0.5)
            got = []
            for k in range(0, len(frames), 25):
                img = cv2.imread(str(s.root / frames["image"].iloc[k]), cv2.IMREAD_GRAYSCALE)
                got.append(poser.register(img, gps[k], gps[min(k + 3, len(gps) - 1)] - gps[max(k - 3, 0)]))
            poses[width] = got
    pairs = [(a, b) for a, b in zip(poses[None], poses[320]) if a is not None and b is not None]
    assert len(pairs) >= 0.8 * len(poses[None])
    apart = [float(np.linalg.norm(Ca - Cb)) for (_, Ca, _), (_, Cb, _) in pairs]
    # most agree to centimetres; a frame whose matches lie far down the road can move a few decimetres
    # along it (0.31 m once matching became deterministic), well within the poses' error against the truth
    assert np.median(apart) < 0.1 and max(apart) < 0.5, apart
    for (Ra, _, _), (Rb, _, _) in pairs:
        assert np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))) < 1.0


def test_tracks_seen_side_by_side_in_one_image_stay_two_signs():
    def track(e, x0):
        members = [dict(frame_index=f, box=(x0 + 3 * f, 100, x0 + 3 * f + 20, 120)) for f in range(10)]
        return dict(sign_class="regulatory--maximum-speed-limit-30--g1", P=np.array([e, 20.0, 2.0]),
                    expected_error_m=1.2, n_frames=10, score=0.9, time=None, members=members)
    # 2.5 m apart, within 2 * hypot(1.2, 1.2) + 0.5 of each other: one sign, unless one image shows both apart
    assert len(observe_stage.merge([track(0.0, 300), track(2.5, 360)], 10.0)) == 2
    assert len(observe_stage.merge([track(0.0, 300), track(2.5, 310)], 10.0)) == 1   # boxes on one object
    # the pair lines up as it passes out of view: boxes that overlap in its last frames, apart in the others
    lined_up = track(2.5, 360)
    lined_up["members"][-1] = dict(lined_up["members"][-1], box=(330, 100, 350, 120))
    assert len(observe_stage.merge([track(0.0, 300), lined_up], 10.0)) == 2
    late = track(2.5, 360)
    late["members"] = [dict(m, frame_index=m["frame_index"] + 12) for m in late["members"]]
    assert len(observe_stage.merge([track(0.0, 300), late], 10.0)) == 1   # one track broken in two
