"""An HTML map of the store (Leaflet, through folium) that opens in any browser.

Layers: the map's signs coloured as they are, the change events by type and
status, their cautionary areas, and the drives' observations; each layer can
be switched on and off, a legend names the colours, and each sign or change
opens a popup (class, dates, evidence; a sign's best detection as a
thumbnail where the store has its frame). Under them, OpenStreetMap's tiles
(with the attribution OSM requires) when the browser is online; offline the
page works as it is, on a blank canvas. Leaflet itself (BSD-2, vendored from
npm's leaflet 1.9.4 in ``mapstore/web``) is written into the page instead of
folium's CDN links, and popups are bound with Leaflet's own ``bindPopup``
(folium's need jQuery), so the file needs no network but for the tiles.
"""

import base64
import html
import re
from pathlib import Path

import cv2
import folium
from branca.element import Element, MacroElement
from jinja2 import Template

from mapstore.outputs.mapillary import later_support, reference_support
from mapstore.store.folders import own_file
from mapstore.taxonomy import CHANGE_MARKERS, SIGN_COLOURS_HEX

OSM_TILES = "https://tile.openstreetmap.org/{z}/{x}/{y}.png"
OSM_ATTRIBUTION = '&copy; <a href="https://www.openstreetmap.org/copyright">OpenStreetMap</a> contributors'
THUMB_PX = 96

WEB = Path(__file__).resolve().parents[1] / "web"   # mapstore/web: Leaflet, shipped offline


class _Popup(MacroElement):
    """A popup bound with Leaflet's own ``bindPopup`` (its HTML as a JSON string, so no markup escapes)."""

    _template = Template("{% macro script(this, kwargs) %}"
                         "{{ this._parent.get_name() }}.bindPopup({{ this.content|tojson }}, {maxWidth: 320});"
                         "{% endmacro %}")

    def __init__(self, content):
        super().__init__()
        self._name = "Popup"
        self.content = content


def _table(title, rows):
    cells = "".join(f"<tr><th style='text-align:left;padding-right:6px'>{html.escape(str(k))}</th>"
                    f"<td>{html.escape(str(v))}</td></tr>" for k, v in rows if v is not None and v == v)
    return f"<b>{html.escape(title)}</b><table>{cells}</table>"


def _thumbnail(store, det):
    """A sign's detection box, cut from its frame, as an inline JPEG (None when the frame is not there)."""
    path = det["image"].get("path")
    img = cv2.imread(str(own_file(store.path, path))) if path else None
    if img is None:
        return None
    x0, y0, x1, y1 = det["bbox"]
    pad = 0.5 * max(x1 - x0, y1 - y0)
    h, w = img.shape[:2]
    crop = img[max(0, int(y0 - pad)):min(h, int(y1 + pad)), max(0, int(x0 - pad)):min(w, int(x1 + pad))]
    if not crop.size:
        return None
    scale = THUMB_PX / max(crop.shape[:2])
    crop = cv2.resize(crop, (max(1, int(crop.shape[1] * scale)), max(1, int(crop.shape[0] * scale))),
                      interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", crop, [cv2.IMWRITE_JPEG_QUALITY, 85])
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode("ascii") if ok else None


def _legend():
    signs = "".join(f"<div><span style='display:inline-block;width:10px;height:10px;border-radius:5px;"
                    f"border:1px solid #000;background:{c}'></span> {html.escape(n)} sign</div>"
                    for n, c in SIGN_COLOURS_HEX.items())
    changes = "".join(f"<div><span style='display:inline-block;width:10px;height:10px;border-radius:5px;"
                      f"border:3px solid {c}'></span> {html.escape(t)}</div>" for t, (_, c) in CHANGE_MARKERS.items())
    # offline the tiles stay grey: the legend says why, so the page does not look broken
    return Element("<div class='mapstore-legend' style='position:absolute;bottom:28px;right:10px;z-index:1000;"
                   "background:rgba(255,255,255,0.9);padding:6px 8px;border-radius:4px;font:12px sans-serif'>"
                   f"<b>signs</b>{signs}<b>changes</b>{changes}"
                   "<div style='color:#555;margin-top:4px'>the blue line: the reference drive;<br>"
                   "background tiles: online only</div></div>")


def web_map(store, out, tiles="openstreetmap"):
    """Write the HTML map of the store to ``out``; ``tiles=None`` leaves out OSM's tiles (a blank canvas)."""
    signs = store.read("semantic_signs")
    cams = store.read("geometric_cameras")
    if not len(cams):
        raise ValueError("the store has no geometric layer yet")
    centre = [float(cams.geometry.y.mean()), float(cams.geometry.x.mean())]
    m = folium.Map(location=centre, zoom_start=19, max_zoom=22, tiles=None, control_scale=True)
    if tiles:
        folium.TileLayer(OSM_TILES if tiles == "openstreetmap" else tiles, attr=OSM_ATTRIBUTION,
                         name="OpenStreetMap (online only)", max_zoom=22, max_native_zoom=19).add_to(m)
    m.get_root().html.add_child(_legend())
    # only Leaflet: no jQuery, Bootstrap or marker plug-ins from CDNs (inlined after rendering)
    m.default_js = [("leaflet", "mapstore-inline://leaflet.js")]
    m.default_css = [("leaflet_css", "mapstore-inline://leaflet.css")]
    route = folium.FeatureGroup(name="reference drive")
    folium.PolyLine([[g.y, g.x] for g in cams.geometry], color="#1f57b4", weight=2, opacity=0.6).add_to(route)
    route.add_to(m)
    g = folium.FeatureGroup(name=f"map signs ({len(signs)})")
    support = reference_support(store, signs) if len(signs) else {}
    later = later_support(store, signs) if len(signs) else {}
    temp = {int(t["semantic_feature_id"]): t for t in store.rows("temporary_signs")
            if t.get("semantic_feature_id") is not None}
    for r in signs.itertuples():
        tip = html.escape(f"{r.sign_class} ({r.method or r.source}, since {r.date_detected})")
        marker = folium.CircleMarker([r.geometry.y, r.geometry.x], radius=6, color="black", weight=1, fill=True,
                                     fill_color=SIGN_COLOURS_HEX.get(r.color, "#000000"), fill_opacity=0.9,
                                     tooltip=tip)
        t = temp.get(int(r.feature_id), {})
        dets = support.get(int(r.feature_id), [])
        seen = dets + later.get(int(r.feature_id), [])
        best = max(seen, key=lambda d: d["score"]) if seen else None
        thumb = _thumbnail(store, best) if best else None
        content = _table(r.sign_class, [("feature", r.feature_id), ("how", r.method or r.source),
                                        ("detected", r.date_detected), ("last seen", t.get("last_seen")),
                                        ("status", t.get("status")), ("confidence", r.confidence),
                                        ("evidence", r.evidence_count), ("reference detections", len(dets)),
                                        ("later detections", len(seen) - len(dets))])
        if thumb:
            content += f"<img src='{thumb}' alt='best detection' style='margin-top:4px'>"
        marker.add_child(_Popup(content))
        marker.add_to(g)
    g.add_to(m)
    areas = store.read("cautionary_areas")
    ga = folium.FeatureGroup(name=f"cautionary areas ({len(areas)})")
    for r in areas.itertuples():
        folium.Polygon([[y, x] for x, y in r.geometry.exterior.coords], color="#ff7f0e", weight=1, fill=True,
                       fill_opacity=0.15, tooltip=f"{r.change_type} ({r.status}), radius {r.radius_m:.1f} m").add_to(ga)
    ga.add_to(m)
    ch = store.read("changes")
    gc = folium.FeatureGroup(name=f"changes ({len(ch)})")
    for r in ch.itertuples():
        colour = CHANGE_MARKERS.get(r.change_type, ("o", "#000000"))[1]
        text = f"{r.change_type} ({r.status}): {r.sign_class}"
        if r.old_class:
            text += f" (was {r.old_class})"
        marker = folium.CircleMarker([r.geometry.y, r.geometry.x], radius=11, color=colour, weight=4, fill=True,
                                     fill_opacity=0.35 if r.status != "rejected" else 0.1, tooltip=html.escape(text))
        marker.add_child(_Popup(_table(f"{r.change_type}: {r.sign_class}", [
            ("status", r.status), ("was", r.old_class), ("day", r.day), ("drive", r.drive),
            ("evidence", r.evidence_count), ("vehicles", r.n_vehicles), ("days", r.n_days)])))
        marker.add_to(gc)
        if r.change_type == "moved" and r.from_lon is not None and r.from_lon == r.from_lon:
            folium.PolyLine([[r.from_lat, r.from_lon], [r.geometry.y, r.geometry.x]], color=colour, weight=2,
                            dash_array="4").add_to(gc)
    gc.add_to(m)
    obs = store.read("realtime_observations")
    go = folium.FeatureGroup(name=f"observations ({len(obs)})", show=False)
    for r in obs.itertuples():
        tip = html.escape(f"{r.drive}: {r.sign_class} ({r.method}, {r.n_frames} frames)")
        folium.CircleMarker([r.geometry.y, r.geometry.x], radius=3, color="#555555", weight=1, tooltip=tip).add_to(go)
    go.add_to(m)
    folium.LayerControl(collapsed=False).add_to(m)
    page = m.get_root().render()
    page = page.replace('<script src="mapstore-inline://leaflet.js"></script>',
                        "<script>" + (WEB / "leaflet.js").read_text() + "</script>")
    page = page.replace('<link rel="stylesheet" href="mapstore-inline://leaflet.css"/>',
                        "<style>" + (WEB / "leaflet.css").read_text() + "</style>")
    # (folium's page keeps an unused @font-face for Bootstrap's glyph font: a font, not code, and never fetched)
    if "mapstore-inline://" in page or re.search(r'<(script|link)[^>]+(src|href)="https?://', page):
        raise RuntimeError("the web map still links to a network resource; folium's page layout changed")
    Path(out).write_text(page, encoding="utf-8")
    return out
