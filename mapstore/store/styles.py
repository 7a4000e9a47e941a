"""Default QGIS styles, stored in the GeoPackage's ``layer_styles`` table.

A QGIS user who opens a store sees a readable map at once: signs drawn by
their colour class, change events by type (shape and colour) and status
(opacity), cautionary areas translucent. The styles are QML documents, the
format QGIS itself writes; both the newer ``Option`` map and the older
``prop`` elements are written, so QGIS 3.x of any minor version reads them.
"""

from xml.sax.saxutils import quoteattr

from mapstore.taxonomy import CHANGE_MARKERS, SEG_COLOURS_HEX, SIGN_COLOURS_HEX

_SHAPES = {"added": "cross_fill", "removed": "cross2", "replaced": "diamond", "moved": "star"}


_ALPHA = {"pending": 255, "permanent": 255, "rejected": 70}


def _rgb(hex_colour, alpha=255):
    h = hex_colour.lstrip("#")
    return f"{int(h[0:2], 16)},{int(h[2:4], 16)},{int(h[4:6], 16)},{alpha}"


def _props(d):
    opts = "".join(f'<Option name={quoteattr(k)} type="QString" value={quoteattr(str(v))}/>' for k, v in d.items())
    props = "".join(f"<prop k={quoteattr(k)} v={quoteattr(str(v))}/>" for k, v in d.items())
    return f'<Option type="Map">{opts}</Option>{props}'


def _marker(name, colour, shape="circle", size=3.2, outline="0,0,0,255"):
    return (f'<symbol type="marker" name={quoteattr(name)} alpha="1" clip_to_extent="1" force_rhr="0">'
            f'<layer class="SimpleMarker" pass="0" locked="0" enabled="1">'
            + _props(dict(color=colour, name=shape, size=size, size_unit="MM", outline_color=outline,
                          outline_width=0.3, outline_style="solid"))
            + "</layer></symbol>")


def _fill(name, colour, outline):
    return (f'<symbol type="fill" name={quoteattr(name)} alpha="1" clip_to_extent="1" force_rhr="0">'
            f'<layer class="SimpleFill" pass="0" locked="0" enabled="1">'
            + _props(dict(color=colour, style="solid", outline_color=outline, outline_width=0.4,
                          outline_style="solid"))
            + "</layer></symbol>")


def _qml(renderer):
    return ("<!DOCTYPE qgis PUBLIC 'http://mrcc.com/qgis.dtd' 'SYSTEM'>"
            f'<qgis version="3.22.0" styleCategories="Symbology">{renderer}</qgis>')


def _categorized(attr, cats):
    """``cats``: (value, label, symbol xml builder taking a name)."""
    c = "".join(f'<category value={quoteattr(v)} symbol="{i}" label={quoteattr(lab)} render="true"/>'
                for i, (v, lab, _) in enumerate(cats))
    s = "".join(sym(str(i)) for i, (_, _, sym) in enumerate(cats))
    return (f'<renderer-v2 type="categorizedSymbol" attr={quoteattr(attr)} symbollevels="0" enableorderby="0" '
            f'forceraster="0"><categories>{c}</categories><symbols>{s}</symbols></renderer-v2>')


def signs_qml():
    cats = [(c, f"{c} sign", lambda n, col=col: _marker(n, _rgb(col))) for c, col in SIGN_COLOURS_HEX.items()]
    return _qml(_categorized("color", cats))


def temporary_qml():
    cols = {"confirmed": "#2ca02c", "pending_added": "#ff7f0e", "pending_removed": "#d62728"}
    cats = [(s, s.replace("_", " "), lambda n, col=col: _marker(n, _rgb(col))) for s, col in cols.items()]
    return _qml(_categorized("status", cats))


def changes_qml():
    cats = []
    for t, (_, col) in CHANGE_MARKERS.items():
        for st, a in _ALPHA.items():
            cats.append((f"{t} ({st})", f"{t}, {st}",
                         # a cross is drawn with its outline alone: give it the change's colour
                         lambda n, col=col, a=a, t=t: _marker(n, _rgb(col, a), _SHAPES[t], 5.0,
                                                              _rgb(col, a) if t == "removed" else f"0,0,0,{a}")))
    return _qml(_categorized("change_type || ' (' || status || ')'", cats))


def points_qml():

    cats = [(c, c, lambda n, col=col: _marker(n, _rgb(col), "circle", 0.6, _rgb(col, 0)))
            for c, col in SEG_COLOURS_HEX.items()]
    return _qml(_categorized("semantic_class", cats))


def small_qml(colour, size):
    def qml():
        sym = _marker("0", _rgb(colour), "circle", size, _rgb(colour, 0))
        return _qml(f'<renderer-v2 type="singleSymbol" symbollevels="0" enableorderby="0" forceraster="0">'
                    f"<symbols>{sym}</symbols></renderer-v2>")
    return qml


def areas_qml():
    sym = _fill("0", _rgb("#ff7f0e", 60), _rgb("#ff7f0e", 200))
    return _qml(f'<renderer-v2 type="singleSymbol" symbollevels="0" enableorderby="0" forceraster="0">'
                f"<symbols>{sym}</symbols></renderer-v2>")


DEFAULTS = {
    "geometric_points": ("points by class", points_qml),
    "geometric_cameras": ("reference cameras", small_qml("#1f57b4", 1.0)),
    "frames": ("frames", small_qml("#ff7f0e", 0.8)),
    "realtime_detections": ("detections", small_qml("#7f7f7f", 1.0)),
    "realtime_observations": ("observations", small_qml("#555555", 2.0)),
    "semantic_signs": ("signs by colour", signs_qml),
    "temporary_signs": ("signs by status", temporary_qml),
    "changes": ("changes by type and status", changes_qml),
    "cautionary_areas": ("cautionary areas", areas_qml),
}


def install(conn, suffixes=("", "_current")):
    """Write the default styles for each layer and its views (``_current``; ``_history`` from schema 0012 on),
    inside the caller's transaction."""
    for table, (name, qml) in DEFAULTS.items():
        text = qml()
        for t in (table + s for s in suffixes):
            conn.execute(
                "INSERT INTO layer_styles (f_table_catalog, f_table_schema, f_table_name, f_geometry_column, "
                "styleName, styleQML, styleSLD, useAsDefault, description, owner, ui) "
                "VALUES ('', '', ?, 'geom', ?, ?, '', 1, ?, 'mapstore', '')",
                (t, name, text, f"mapstore default: {name}"))
