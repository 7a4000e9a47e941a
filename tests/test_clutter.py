"""``synth --clutter``: posters, logos, red brick and kerbside boards, none of them a sign, on the same street."""

import json

import cv2
import numpy as np

from mapstore.synth import clutter
from mapstore.synth.world import synth


def test_a_cluttered_world_is_the_plain_world_of_its_seed_with_boards_clear_of_every_sign(tmp_path, run_cli):
    plain, busy = tmp_path / "plain", tmp_path / "busy"
    synth(plain, seed=77, length_m=150, days=2, width=320, height=180, fps=5, labels_every=10)
    r = run_cli("synth", busy, "--seed", "77", "--length-m", "150", "--days", "2", "--width", "320", "--height",
                "180", "--fps", "5", "--labels-every", "10", "--clutter", "-q")
    assert r.exit_code == 0 and "boards and decorated facades" in r.output, r.output
    boards = json.loads((busy / "world.json").read_text())["clutter"]["boards"]
    assert boards >= 4, boards
    # the same street, signs, changes, poses and boxes: the clutter draws from a generator of its own
    for truth in ("signs_day1.geojson", "signs_day2.geojson", "changes.geojson", "boxes_day1.json", "poses_day2.csv"):
        assert (plain / "truth" / truth).read_bytes() == (busy / "truth" / truth).read_bytes(), truth
    assert (plain / "day1" / "video.mp4").read_bytes() != (busy / "day1" / "video.mp4").read_bytes()
    # the boards are no sign in the label maps: the sign pixels are the plain world's
    sign = json.loads((busy / "world.json").read_text())["seg_classes"].index("traffic-sign")
    for p in sorted((busy / "truth" / "labels_day1").glob("*.png")):
        a, b = cv2.imread(str(p), cv2.IMREAD_UNCHANGED), cv2.imread(str(plain / "truth" / "labels_day1" / p.name),
                                                                    cv2.IMREAD_UNCHANGED)
        assert np.array_equal(a == sign, b == sign) or (a == sign).sum() <= (b == sign).sum(), p.name
    r = run_cli("synth", tmp_path / "fleet", "--vehicles", "2", "--clutter")
    assert r.exit_code == 2 and "leave out --vehicles" in r.output, r.output


def test_kerbside_boards_keep_clear_of_the_signs():
    rng = np.random.default_rng(0)
    s = np.arange(0, 200, 0.5)
    xy = np.stack([s, np.zeros_like(s)], -1)
    nrm = np.tile([0.0, -1.0], (len(s), 1))
    signs = [dict(e=e, n=-5.0) for e in (20.0, 60.0, 61.0, 150.0)]
    places = clutter.board_places(rng, xy, s, signs, nrm, 3.5)
    assert len(places) >= 6
    for c, f in places:
        assert min(np.hypot(c[0] - g["e"], c[1] - g["n"]) for g in signs) >= clutter.BOARD_CLEARANCE_M
        assert abs(np.linalg.norm(f) - 1) < 1e-6 and 4.3 <= abs(c[1]) <= 5.1
