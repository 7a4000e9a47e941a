"""``mapstore synth``: a street world with known truth, rendered day by day.
"""

import datetime as dt
import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mapstore.errors import BadInput
from mapstore.geo import LocalFrame
from mapstore.synth.clutter import board_places
from mapstore.synth.drive import day_configs, drive_poses, gps_track, quat_from_matrix
from mapstore.synth.faces import read_faces
from mapstore.synth.lens import Lens, focal_for_fov
from mapstore.synth.render import Renderer, sign_box
from mapstore.synth.scene import (
    CHANGE_RADIUS,
    ROAD_HALF_WIDTH,
    ROUTES,
    board_quads,
    build_static_scene,
    gentle_polyline,
    ground_texture,
    make_changes,
    place_signs,
    pole_quads,
    route_polyline,
    sign_quads,
    tangent,
)
from mapstore.synth.textures import solid_texture
from mapstore.synth.writers import changes_geojson, open_video, signs_geojson, write_day_truth, write_gpx, write_nmea
from mapstore.taxonomy import SEG_CLASSES


def synth(outdir, seed=0, length_m=300.0, days=2, width=1280, height=720, fps=10, progress=None,
          overwrite=False, labels_every=5, route="loop", fov_deg=None, k1=0.0, k2=0.0, real_faces=None,
          gps_noise_m=1.5, gps_bias_m=1.5, clutter=False):
    """Write a synthetic world to ``outdir`` (layout in the module docstring). Returns world.json's dict.

    ``progress(step, done, total)`` is called as frames are rendered. Every
    ``labels_every``-th frame's class map (``SEG_CLASSES``, quarter resolution,
    PNG) goes to ``truth/labels_dayN/`` (0: none). ``route``: ``loop`` (a block with four corners) or
    ``gentle`` (bends of at most 30 degrees over 20 m, no corner). ``fov_deg``: every day's camera sees
    this horizontal field as a pinhole (otherwise each day draws its own, 66-78 degrees); ``k1``, ``k2``:
    radial distortion on top (COLMAP's RADIAL model, negative for a barrel lens). ``real_faces``: a
    GTSRB-layout folder whose photographs become the faces of the classes it has (:mod:`.faces`).
    ``gps_noise_m``: each fix's white noise (horizontal sigma); ``gps_bias_m``: the amplitude of the bias
    that drifts under it over one to three minutes, as a receiver's does. ``clutter``: posters, logos and
    red brick on the facades and advertising boards by the kerb (:mod:`.clutter`), none of them a sign;
    the street, its signs and changes stay those of the plain world of the seed.
    """
    outdir = Path(outdir)
    if outdir.exists() and any(outdir.iterdir()) and not overwrite:
        raise BadInput(f"{outdir} exists and is not empty; choose another folder or pass --overwrite")
    if days < 1:
        raise BadInput("--days must be at least 1")
    if length_m < 60:
        raise BadInput("--length-m must be at least 60 metres")
    if width < 160 or height < 90:
        raise BadInput("the image size must be at least 160x90")
    if gps_noise_m < 0 or gps_bias_m < 0:
        raise BadInput("--gps-noise-m and --gps-bias-m must not be negative")
    if route not in ROUTES:
        raise BadInput(f"unknown --route {route!r}; use one of: {', '.join(ROUTES)}")
    focal = focal_for_fov(width, fov_deg) if fov_deg else None
    faces = read_faces(real_faces) if real_faces else None   # read before any frame is rendered
    rng = np.random.default_rng(seed)
    frame, xy, s, scene, first = street(rng, seed, length_m, route, clutter)
    signs_by_day = {1: first}
    changes = []
    for d in range(2, days + 1):
        signs_by_day[d], ch = make_changes(rng, signs_by_day[d - 1], xy, s)
        if d == 2:
            changes = ch
    configs = day_configs(rng, days, width)
    back_tex = scene.add_texture(solid_texture((140, 140, 140), 16, 16))
    pole_tex = scene.add_texture(solid_texture((150, 150, 150)))
    boards = []
    if clutter:   # after every day's signs are known: a board keeps clear of each
        crng = np.random.default_rng([seed, 3])
        t = tangent(xy)
        boards = board_places(crng, xy, s, [c for day in signs_by_day.values() for c in day],
                              np.stack([t[:, 1], -t[:, 0]], -1), ROAD_HALF_WIDTH)
        scene.quads += board_quads(scene, crng, boards, pole_tex)
    (outdir / "truth").mkdir(parents=True, exist_ok=True)
    world = dict(seed=seed, length_m=length_m, route=route, seg_classes=SEG_CLASSES, labels_every=labels_every,
                 route_length_m=float(s[-1]), days=days, fps=fps,
                 width=width, height=height, origin=frame.as_dict(),
                 quaternion_convention="camera-to-local-ENU; camera x right, y down, z forward",
                 real_faces=dict(folder=str(real_faces), classes=sorted(faces)) if faces else None,
                 clutter=dict(boards=len(boards), facades="posters, logos, red brick") if clutter else None,
                 gps=dict(rate_hz=1, noise_m=gps_noise_m, bias_m=gps_bias_m, vertical_noise_m=2.0),
                 change_radius_m=CHANGE_RADIUS, cameras={})
    total = 0
    plans = []
    for cfg in configs:
        if focal:
            cfg.focal = focal
        times, C, Rs, _ = drive_poses(xy, s, cfg, fps)
        plans.append((cfg, times, C, Rs))
        total += len(times)
    done = 0
    for cfg, times, C, Rs in plans:
        day_dir = outdir / f"day{cfg.day}"
        day_dir.mkdir(parents=True, exist_ok=True)
        K = np.array([[cfg.focal, 0, width / 2 + rng.uniform(-4, 4)], [0, cfg.focal, height / 2 + rng.uniform(-4, 4)],
                      [0, 0, 1.0]])
        lens = Lens(K, width, height, k1, k2) if (k1 or k2) else None
        world["cameras"][f"day{cfg.day}"] = dict(model="RADIAL" if lens else "PINHOLE", width=width, height=height,
                                                 fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]),
                                                 cy=float(K[1, 2]), **(dict(k1=k1, k2=k2) if lens else {}),
                                                 fov_deg=float(math.degrees(2 * math.atan(width / 2 / K[0, 0]))),
                                                 start_time=cfg.start.isoformat().replace("+00:00", "Z"),
                                                 frames=len(times), mount_pitch_deg=cfg.pitch_deg,
                                                 mount_yaw_deg=cfg.yaw_deg, mount_height_m=cfg.cam_height)
        signs = signs_by_day[cfg.day]
        tex_cache = {}
        extra = []
        for c in signs:
            extra += sign_quads(scene, c, tex_cache, back_tex, faces)
            extra += pole_quads(np.array([c["e"], c["n"]]) - np.array(c["facing"]) * 0.08,
                                c["z"] - c["size"] / 2 + 0.05, 0.04, pole_tex)
        poses_rows, boxes, done = render_drive(outdir, Camera(cfg, times, C, Rs, K, (width, height), lens),
                                               Street(scene, extra, signs, frame), fps, labels_every, seed,
                                               (done, total, progress))
        write_day_truth(outdir / "truth", cfg.day, poses_rows, boxes, signs_geojson(signs, frame))
        track = gps_track(rng, times, C, frame, cfg.start, noise_m=gps_noise_m, bias_m=gps_bias_m)
        write_gpx(track, day_dir / "track.gpx")
        write_nmea(track, day_dir / "track.nmea")
    (outdir / "truth" / "changes.geojson").write_text(json.dumps(changes_geojson(changes, frame), indent=1))
    lon, lat, _ = frame.to_wgs84(xy[:, 0], xy[:, 1], 0.0)
    world["route_wgs84"] = [[round(float(a), 7), round(float(b), 7)] for a, b in zip(lon[::10], lat[::10])]
    (outdir / "world.json").write_text(json.dumps(world, indent=1))
    return world


def street(rng, seed, length_m, route, clutter=False):
    """The street of a world: its local frame, route (points, arc length), static scene with its ground, and
    day 1's signs, drawn from ``rng`` in this order (a world of a seed stays the world it was). ``clutter``
    decorates the facades from a generator of its own, so the rest is drawn as without it."""
    frame = LocalFrame(lon0=float(13.40 + rng.uniform(-0.05, 0.05)), lat0=float(52.50 + rng.uniform(-0.05, 0.05)),
                       h0=float(rng.uniform(30, 60)))
    # the gentle route draws from its own generator: a loop world of a seed stays the world it was
    xy, s = route_polyline(length_m) if route == "loop" else gentle_polyline(np.random.default_rng([seed, 1]), length_m)
    scene = build_static_scene(rng, xy, s, np.random.default_rng([seed, 2]) if clutter else None)
    pad = 40.0
    bounds = (xy[:, 0].min() - pad, xy[:, 1].min() - pad, xy[:, 0].max() + pad, xy[:, 1].max() + pad)
    scene.ground_ppm = 20.0
    scene.ground, scene.ground_labels = ground_texture(rng, xy, bounds, scene.ground_ppm)
    scene.ground_bounds = bounds
    signs = place_signs(rng, xy, s, max(6, int(s[-1] / 18)), **({} if route == "loop" else dict(max_turn=0.01)))
    return frame, xy, s, scene, signs


@dataclass(frozen=True)
class Camera:
    """One drive's camera: its day's configuration (:class:`DayConfig`), the frames' times and true poses
    (centres ``C``, rotations ``Rs``), the intrinsics ``K`` and image ``size``, and a distorted ``lens``
    (drawn on its pinhole canvas and remapped; None: a pinhole)."""

    cfg: object
    times: np.ndarray
    C: np.ndarray
    Rs: np.ndarray
    K: np.ndarray
    size: tuple
    lens: object = None


@dataclass(frozen=True)
class Street:
    """What a drive sees: the scene, the quads drawn on top of it (signs, poles, a truck), the signs
    standing, and the world's local frame."""

    scene: object
    extra: list
    signs: list
    frame: object


def render_drive(outdir, cam, street, fps, labels_every, seed, counter, drive=None, noise_seed=None):
    """Render one drive (``cam`` through ``street``) into its video (and every ``labels_every``-th class
    map); returns the true poses' rows, the signs' true boxes and the frames rendered so far (``counter``:
    done, total, progress). ``drive``: a fleet drive's name (its video in ``drives/NAME/``, its labels in
    ``truth/labels_NAME/``), else ``dayN``."""
    import av

    cfg, times, C, Rs, K, size, lens = cam.cfg, cam.times, cam.C, cam.Rs, cam.K, cam.size, cam.lens
    scene, extra, signs, frame = street.scene, street.extra, street.signs, street.frame
    done, total, progress = counter
    width, height = size
    renderer = Renderer(scene, K, width, height) if lens is None else Renderer(scene, lens.canvas_K, *lens.canvas_size)
    video_dir = outdir / "drives" / drive if drive else outdir / f"day{cfg.day}"
    video, stream = open_video(video_dir / "video.mp4", width, height, fps, cfg.start)
    boxes = []
    poses_rows = []
    noise_rng = np.random.default_rng(seed * 100 + cfg.day if noise_seed is None else noise_seed)
    try:
        lab_dir = outdir / "truth" / f"labels_{drive or f'day{cfg.day}'}"
        if labels_every:
            lab_dir.mkdir(parents=True, exist_ok=True)
        for i, (t, Ci, Ri) in enumerate(zip(times, C, Rs)):
            want = bool(labels_every) and i % labels_every == 0
            img = renderer.render(Ri, Ci, extra=extra, labels=want)
            if want:
                img, lab = img
                if lens is not None:
                    lab = lens.remap(lab, nearest=True)
                small = cv2.resize(lab, (width // 4, height // 4), interpolation=cv2.INTER_NEAREST)
                cv2.imwrite(str(lab_dir / f"{i:06d}.png"), small)
            if lens is not None:
                img = lens.remap(img)
            img = img * cfg.brightness * np.array(cfg.tint) + noise_rng.normal(0, 2.5, img.shape)
            frame_img = np.clip(img, 0, 255).astype(np.uint8)
            for p in stream.encode(av.VideoFrame.from_ndarray(frame_img, format="bgr24")):
                video.mux(p)
            when = cfg.start + dt.timedelta(seconds=float(t))
            lon, lat, h = frame.to_wgs84(Ci[0], Ci[1], Ci[2])
            q = quat_from_matrix(Ri.T)
            poses_rows.append([when.isoformat(timespec="milliseconds").replace("+00:00", "Z"),
                               f"{float(lat):.9f}", f"{float(lon):.9f}", f"{float(h):.4f}",
                               *(f"{v:.9f}" for v in q)])
            for c in signs:
                b = sign_box(c, Ri, Ci, K, width, height, lens)
                if b is not None and (b[2] - b[0]) >= 4:
                    boxes.append(dict(frame=i, time=poses_rows[-1][0], sign_id=c["id"],
                                      sign_class=c["sign_class"], box=[round(v, 1) for v in b],
                                      distance_m=float(np.linalg.norm(np.array([c["e"], c["n"], c["z"]]) - Ci)),
                                      visible=round(renderer.visible.get(c["id"], 0.0), 2)))
            done += 1
            if progress:
                progress("render", done, total)
        for p in stream.encode():
            video.mux(p)
    finally:
        video.close()
    return poses_rows, boxes, done
