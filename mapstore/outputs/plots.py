"""Pictures where people would rather look: maps of worlds, drives and signs (matplotlib, Agg).
"""

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mapstore.evaluation import truth as truth_mod
from mapstore.geo import LocalFrame  # noqa: E402
from mapstore.taxonomy import CHANGE_MARKERS, SEG_COLOURS_HEX, SIGN_COLORS, SIGN_COLOURS_HEX, short_name


def plot_world(world_dir, png):
    """A top view of a synthetic world: both days' routes, day 1's signs, and the changes of day 2."""
    world_dir = Path(world_dir)
    world = json.loads((world_dir / "world.json").read_text())
    o = world["origin"]
    frame = LocalFrame(o["lon0"], o["lat0"], o["h0"])
    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    for day, style in ((1, "-"), (2, "--")):
        rows = truth_mod.poses(world_dir, f"day{day}")
        if not rows:
            continue
        e, n, _ = frame.to_local([float(r["lon"]) for r in rows], [float(r["lat"]) for r in rows], 0.0)
        ax.plot(e, n, style, color="#555555", lw=1.2, label=f"day {day} drive ({len(rows)} frames)")
        ax.annotate("start", (e[0], n[0]), fontsize=8)
    signs = truth_mod.truth_signs(world_dir, ["day1"])
    for t in signs:
        e, n, _ = frame.to_local(t["lon"], t["lat"], 0.0)
        c = SIGN_COLOURS_HEX.get(SIGN_COLORS.get(t["sign_class"]), "k")
        ax.scatter(e, n, s=40, color=c, edgecolor="k", zorder=3)
        ax.annotate(short_name(t["sign_class"]), (e, n), fontsize=6, xytext=(3, 3), textcoords="offset points")
    changes = truth_mod.changes(world_dir)
    seen = set()
    for f in changes:
        p = f["properties"]
        lon, lat = f["geometry"]["coordinates"][:2]
        e, n, _ = frame.to_local(lon, lat, 0.0)
        m, c = CHANGE_MARKERS[p["change_type"]]
        ax.scatter(e, n, s=160, marker=m, color=c, zorder=4, alpha=0.85,
                   label=None if p["change_type"] in seen else f"day 2: {p['change_type']}")
        seen.add(p["change_type"])
        if "from_lon" in p:
            fe, fn, _ = frame.to_local(p["from_lon"], p["from_lat"], 0.0)
            ax.annotate("", (e, n), (fe, fn), arrowprops=dict(arrowstyle="->", color=c))
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"synthetic world, seed {world['seed']}: {len(signs)} signs on day 1, {len(changes)} changes")
    ax.legend(loc="upper right", fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)
    return png


def plot_geometric(store, png, truth_dir=None):
    """Top view of the geometric layer: sparse points, reference cameras, the frames' GPS and (synthetic
    worlds) the true path."""
    cams = store.read("geometric_cameras")
    pts = store.read("geometric_points")
    frames = store.read("frames")
    if not len(cams):
        raise ValueError("the store has no geometric layer yet")
    frame = LocalFrame(float(cams.geometry.x.mean()), float(cams.geometry.y.mean()), 0.0)
    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    if len(pts):
        e, n, _ = frame.to_local(pts.geometry.x.to_numpy(), pts.geometry.y.to_numpy(), 0.0)
        rgb = np.stack([pts["color_r"], pts["color_g"], pts["color_b"]], -1).astype(float) / 255
        ax.scatter(e, n, s=0.3, c=rgb, alpha=0.6, linewidths=0, label=f"sparse points ({len(pts)})")
    f = frames[frames["drive"].isin(set(cams["drive"]))]
    e, n, _ = frame.to_local(f.geometry.x.to_numpy(), f.geometry.y.to_numpy(), 0.0)
    ax.plot(e, n, ".", color="#ff7f0e", ms=2, label="frames' GPS")
    e, n, _ = frame.to_local(cams.geometry.x.to_numpy(), cams.geometry.y.to_numpy(), 0.0)
    ax.plot(e, n, "-", color="#1f57b4", lw=1.5, label=f"reconstructed cameras ({len(cams)})")
    # frame the street, not the few far points a sparse model always has
    pad = 30.0
    ax.set_xlim(e.min() - pad, e.max() + pad)
    ax.set_ylim(n.min() - pad, n.max() + pad)
    if truth_dir is not None:
        for day in truth_mod.pose_days(truth_dir)[:1]:
            rows = truth_mod.poses(truth_dir, day)
            te, tn, _ = frame.to_local([float(r["lon"]) for r in rows], [float(r["lat"]) for r in rows], 0.0)
            ax.plot(te, tn, "--", color="k", lw=0.8, label="true path (evaluation only)")
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title("geometric layer: SfM model geo-registered to WGS84")
    ax.legend(loc="upper right", fontsize=7, markerscale=4)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)
    return png


def plot_signs(store, png, truth=None, at=None, title=None, changes=True):
    """Top view of the semantic layer: labelled points, the map's signs, (optionally) the truth and the changes.

    ``truth``: a synthetic world's folder or a GeoJSON of true signs, drawn
    as rings for comparison (evaluation only).
    """
    fig, ax = plt.subplots(figsize=(9, 9), dpi=110)
    _draw_signs(ax, store, truth, at, title, changes)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)
    return png


def plot_before_after(store, png, before, truth=None):
    """Two maps side by side: the semantic layer at version ``before`` and now, with the change events marked."""
    fig, axes = plt.subplots(1, 2, figsize=(16, 8.5), dpi=100)
    n0 = store.count("semantic_signs", at=before)
    _draw_signs(axes[0], store, truth, before, f"before: version {before}, {n0} signs", changes=False)
    ch = store.read("changes")
    kinds = ", ".join(f"{(ch['change_type'] == k).sum()} {k}" for k in CHANGE_MARKERS if (ch["change_type"] == k).any())
    _draw_signs(axes[1], store, None, None, f"after: version {store.head()}, {store.count('semantic_signs')} signs; "
                f"changes: {kinds or 'none'}", changes=True)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)
    return png


def _draw_signs(ax, store, truth, at, title, changes):

    signs = store.read("semantic_signs", at=at)
    cams = store.read("geometric_cameras", at=at)
    if not len(cams):
        raise ValueError("the store has no geometric layer yet")
    frame = LocalFrame(float(cams.geometry.x.mean()), float(cams.geometry.y.mean()), 0.0)
    pts = store.read("geometric_points", at=at)
    if len(pts):
        e, n, _ = frame.to_local(pts.geometry.x.to_numpy(), pts.geometry.y.to_numpy(), 0.0)
        cls = pts["semantic_class"].fillna("other").to_numpy()
        for c, col in SEG_COLOURS_HEX.items():
            m = cls == c
            if m.any():
                ax.scatter(e[m], n[m], s=0.4 if c != "traffic-sign" else 2, color=col, linewidths=0,
                           alpha=0.7, label=f"points: {c} ({int(m.sum())})")
    e, n, _ = frame.to_local(cams.geometry.x.to_numpy(), cams.geometry.y.to_numpy(), 0.0)
    ax.plot(e, n, "-", color="#1f57b4", lw=1.0, alpha=0.6, label="reference cameras")
    pad = 30.0
    ax.set_xlim(e.min() - pad, e.max() + pad)
    ax.set_ylim(n.min() - pad, n.max() + pad)
    if truth is not None:
        tr = truth_mod.truth_signs(truth, sorted(set(cams["drive"])))
        te, tn, _ = frame.to_local([t["lon"] for t in tr], [t["lat"] for t in tr], 0.0)
        ax.scatter(te, tn, s=140, facecolors="none", edgecolors="k", linewidths=1.2, zorder=3,
                   label=f"true signs ({len(tr)}, evaluation only)")
    if len(signs):
        se, sn, _ = frame.to_local(signs.geometry.x.to_numpy(), signs.geometry.y.to_numpy(), 0.0)
        ax.scatter(se, sn, s=45, c=[SIGN_COLOURS_HEX.get(c, "k") for c in signs["color"]], edgecolor="k", zorder=4,
                   label=f"map signs ({len(signs)})")
        for x, y, c in zip(se, sn, signs["sign_class"]):
            ax.annotate(short_name(c), (x, y), fontsize=6, xytext=(4, 4), textcoords="offset points")
    if changes:
        ch = store.read("changes", at=at)
        seen = set()
        for r in ch.itertuples():
            x, y, _ = frame.to_local(r.geometry.x, r.geometry.y, 0.0)
            m, c = CHANGE_MARKERS.get(r.change_type, ("o", "k"))
            lab = f"change: {r.change_type} ({r.status})"
            ax.scatter(x, y, s=220, marker=m, color=c, alpha=0.8 if r.status != "rejected" else 0.25, zorder=5,
                       label=None if lab in seen else lab)
            seen.add(lab)
            if r.from_lon is not None and not (isinstance(r.from_lon, float) and np.isnan(r.from_lon)):
                fx, fy, _ = frame.to_local(r.from_lon, r.from_lat, 0.0)
                ax.annotate("", (x, y), (fx, fy), arrowprops=dict(arrowstyle="->", color=c))
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title or f"semantic layer: {len(signs)} signs", fontsize=9)
    leg = ax.legend(loc="upper right", fontsize=6)
    for h in getattr(leg, "legend_handles", []):
        if hasattr(h, "set_sizes"):
            h.set_sizes([25])
    ax.grid(alpha=0.3)
