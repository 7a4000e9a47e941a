"""An HTML map of the store (Leaflet, through folium) that opens in any browser.

Layers: the map's signs coloured as they are, the change events by type and
status, their cautionary areas, and the drives' observations; each layer can
be switched on and off. The base map is a blank canvas unless ``tiles`` is
given: the tool runs offline and a vendor's tiles need a network. For the
same reason Leaflet itself (BSD-2, vendored from npm's leaflet 1.9.4 in
``mapstore/web``) is written into the page instead of folium's CDN links,
so the file works where it is opened, network or not.
"""

import html
import re
from pathlib import Path

import folium

from mapstore.taxonomy import CHANGE_MARKERS, SIGN_COLOURS_HEX

WEB = Path(__file__).resolve().parents[1] / "web"   # mapstore/web: Leaflet, shipped offline


def web_map(store, out, tiles=None):
    signs = store.read("semantic_signs")
    cams = store.read("geometric_cameras")
    if not len(cams):
        raise ValueError("the store has no geometric layer yet")
    centre = [float(cams.geometry.y.mean()), float(cams.geometry.x.mean())]
    m = folium.Map(location=centre, zoom_start=19, max_zoom=22, tiles=tiles, control_scale=True)
    # only Leaflet: no jQuery, Bootstrap or marker plug-ins from CDNs (inlined after rendering)
    m.default_js = [("leaflet", "mapstore-inline://leaflet.js")]
    m.default_css = [("leaflet_css", "mapstore-inline://leaflet.css")]
    route = folium.FeatureGroup(name="reference drive")
    folium.PolyLine([[g.y, g.x] for g in cams.geometry], color="#1f57b4", weight=2, opacity=0.6).add_to(route)
    route.add_to(m)
    g = folium.FeatureGroup(name=f"map signs ({len(signs)})")
    for r in signs.itertuples():
        # tooltips, not popups: folium's popups need jQuery, which this offline page leaves out
        tip = html.escape(f"{r.sign_class} ({r.method or r.source}, since {r.date_detected})")
        folium.CircleMarker([r.geometry.y, r.geometry.x], radius=6, color="black", weight=1, fill=True,
                            fill_color=SIGN_COLOURS_HEX.get(r.color, "#000000"), fill_opacity=0.9,
                            tooltip=tip).add_to(g)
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
        folium.CircleMarker([r.geometry.y, r.geometry.x], radius=11, color=colour, weight=4, fill=True,
                            fill_opacity=0.35 if r.status != "rejected" else 0.1,
                            tooltip=html.escape(text)).add_to(gc)
        if r.change_type == "moved" and r.from_lon is not None and r.from_lon == r.from_lon:
            folium.PolyLine([[r.from_lat, r.from_lon], [r.geometry.y, r.geometry.x]], color=colour, weight=2,
                            dash_array="4").add_to(gc)
    gc.add_to(m)
    obs = store.read("realtime_observations")
    go = folium.FeatureGroup(name=f"observations ({len(obs)})", show=False)
    for r in obs.itertuples():
        folium.CircleMarker([r.geometry.y, r.geometry.x], radius=3, color="#555555", weight=1,
                            tooltip=html.escape(f"{r.drive}: {r.sign_class} ({r.method}, {r.n_frames} frames)")).add_to(go)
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
