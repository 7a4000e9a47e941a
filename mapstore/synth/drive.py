"""Drives through the synthetic world: each day's camera, its poses, and the GPS it would log.
"""

import datetime as dt
import math
from dataclasses import dataclass

import numpy as np

from mapstore.synth.render import look_rotation
from mapstore.synth.scene import LANE_OFFSET, tangent


@dataclass
class DayConfig:
    day: int
    start: dt.datetime
    focal: float
    pitch_deg: float
    yaw_deg: float
    cam_height: float
    brightness: float
    tint: tuple
    speed: float
    phase: float


def day_configs(rng, days, width):
    base = dt.datetime(2026, 5, 4, 8, 0, 0, tzinfo=dt.UTC)
    out = []
    for d in range(1, days + 1):
        out.append(DayConfig(
            day=d,
            start=base + dt.timedelta(days=d - 1, hours=int(rng.integers(0, 6)), minutes=int(rng.integers(0, 50))),
            focal=float(width * rng.uniform(0.62, 0.78)),
            pitch_deg=float(rng.uniform(-3.0, 0.0)),
            yaw_deg=float(rng.uniform(-1.5, 1.5)),
            cam_height=float(rng.uniform(1.35, 1.55)),
            brightness=float(rng.uniform(0.8, 1.15)),
            tint=tuple(float(v) for v in rng.uniform(0.92, 1.08, 3)),
            speed=float(rng.uniform(6.0, 8.0)),
            phase=float(rng.uniform(0, 2 * math.pi)),
        ))
    return out


def drive_poses(xy, s, cfg, fps):
    """True camera poses along the route: (times s, centres Nx3 local, R world-to-camera Nx3x3, yaw)."""
    ls_total = s[-1]
    n = int(ls_total / cfg.speed * fps)
    # speed varies gently; arclength of each frame
    tt = np.arange(n) / fps
    speed = cfg.speed * (1 + 0.15 * np.sin(2 * math.pi * tt / 23.0 + cfg.phase))
    arc = np.concatenate([[0.0], np.cumsum(speed[:-1] / fps)])
    arc = arc[arc < ls_total - 1.0]
    tt = tt[: len(arc)]
    px = np.interp(arc, s, xy[:, 0])
    py = np.interp(arc, s, xy[:, 1])
    t = tangent(xy)
    tx, ty = np.interp(arc, s, t[:, 0]), np.interp(arc, s, t[:, 1])
    nx, ny = ty, -tx
    wander = LANE_OFFSET + 0.25 * np.sin(2 * math.pi * arc / 37.0 + cfg.phase)
    cx, cy = px + nx * wander, py + ny * wander
    # heading follows the driven path
    dx, dy = np.gradient(cx), np.gradient(cy)
    yaw = np.arctan2(dy, dx)
    yaw = np.unwrap(yaw)
    C = np.stack([cx, cy, np.full_like(cx, cfg.cam_height) + 0.02 * np.sin(tt * 3.1)], -1)
    Rs = np.array([look_rotation(y + math.radians(cfg.yaw_deg), math.radians(cfg.pitch_deg) + 0.004 * math.sin(a * 0.7))
                   for y, a in zip(yaw, arc)])
    return tt, C, Rs, yaw


def gps_track(rng, times, C, frame, start, noise_m=1.5, bias_m=1.5):
    """1 Hz GPS fixes with white noise and a slow bias drift, covering the whole drive."""
    t_end = times[-1]
    ts = np.arange(-2.0, t_end + 3.0, 1.0)
    ex = np.interp(ts, times, C[:, 0])
    ny = np.interp(ts, times, C[:, 1])
    phase = rng.uniform(0, 2 * math.pi, 4)
    period = rng.uniform(60, 200, 2)
    bias_e = bias_m * np.sin(2 * math.pi * ts / period[0] + phase[0])
    bias_n = bias_m * np.cos(2 * math.pi * ts / period[1] + phase[1])
    e = ex + bias_e + rng.normal(0, noise_m / math.sqrt(2), len(ts))
    n = ny + bias_n + rng.normal(0, noise_m / math.sqrt(2), len(ts))
    u = np.full(len(ts), 0.0) + 1.2 + 1.5 * np.sin(2 * math.pi * ts / 150 + phase[2]) + rng.normal(0, 2.0, len(ts))
    lon, lat, h = frame.to_wgs84(e, n, u)
    de, dn = np.gradient(ex), np.gradient(ny)
    speed = np.hypot(de, dn)
    course = np.degrees(np.arctan2(de, dn)) % 360
    when = [start + dt.timedelta(seconds=float(x)) for x in ts]
    return dict(time=when, lon=lon, lat=lat, h=h, speed=speed, course=course)


def quat_from_matrix(M):
    """(w, x, y, z) of a rotation matrix (Shepperd's method)."""
    tr = np.trace(M)
    if tr > 0:
        S = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * S, (M[2, 1] - M[1, 2]) / S, (M[0, 2] - M[2, 0]) / S, (M[1, 0] - M[0, 1]) / S
    elif M[0, 0] > M[1, 1] and M[0, 0] > M[2, 2]:
        S = math.sqrt(1.0 + M[0, 0] - M[1, 1] - M[2, 2]) * 2
        w, x, y, z = (M[2, 1] - M[1, 2]) / S, 0.25 * S, (M[0, 1] + M[1, 0]) / S, (M[0, 2] + M[2, 0]) / S
    elif M[1, 1] > M[2, 2]:
        S = math.sqrt(1.0 + M[1, 1] - M[0, 0] - M[2, 2]) * 2
        w, x, y, z = (M[0, 2] - M[2, 0]) / S, (M[0, 1] + M[1, 0]) / S, 0.25 * S, (M[1, 2] + M[2, 1]) / S
    else:
        S = math.sqrt(1.0 + M[2, 2] - M[0, 0] - M[1, 1]) * 2
        w, x, y, z = (M[1, 0] - M[0, 1]) / S, (M[0, 2] + M[2, 0]) / S, (M[1, 2] + M[2, 1]) / S, 0.25 * S
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q
