"""The one source of the map's vocabulary: sign classes, segmentation classes and their colours.

The paper's 24 traffic-sign classes in Mapillary's taxonomy, each sign's dominant
colour (the semantic layer's ``color``), the segmenter's classes, and the colours
the plots, the web map and the QGIS styles draw them in.
"""


# The paper's Table (Trajectories A and G), in Mapillary's taxonomy.
SIGN_CLASSES = [
    "information--pedestrians-crossing--g1",
    "regulatory--shared-path-pedestrians-and-bicycles--g1",
    "information--dead-end-except-bicycles--g1",
    "complementary--obstacle-delineator--g2",
    "complementary--one-direction-right--g1",
    "regulatory--pass-on-either-side--g1",
    "regulatory--maximum-speed-limit-40--g1",
    "regulatory--maximum-speed-limit-30--g1",
    "regulatory--end-of-maximum-speed-limit-40--g1",
    "regulatory--no-pedestrians-or-bicycles--g2",
    "warning--junction-with-a-side-road-perpendicular-right--g1",
    "regulatory--no-motor-vehicles--g6",
    "regulatory--no-parking--g1",
    "regulatory--roundabout--g1",
    "regulatory--turn-right--g1",
    "regulatory--no-stopping--g1",
    "information--parking--g1",
    "warning--roadworks--g1",
    "regulatory--stop--g1",
    "regulatory--keep-left--g1",
    "warning--t-roads--g1",
    "regulatory--keep-right--g1",
    "regulatory--yield--g1",
    "complementary--buses--g1",
]


# the sign's dominant colour, as stored in the semantic layer's `color`
SIGN_COLORS = {c: ("blue" if any(k in c for k in ("pedestrians-crossing", "shared-path", "dead-end",
                                                   "one-direction", "pass-on", "roundabout", "turn-right",
                                                   "parking--g1", "keep-", "buses"))
                   else "yellow" if "delineator" in c else "red")
               for c in SIGN_CLASSES}
SIGN_COLORS["regulatory--end-of-maximum-speed-limit-40--g1"] = "white"
SIGN_COLORS["regulatory--no-parking--g1"] = "red"


# semantic classes of the rendered label maps (and of the segmenter)
SEG_CLASSES = ["other", "road", "sky", "building", "vegetation", "pole", "traffic-sign", "vehicle"]
SEG_SIGN = SEG_CLASSES.index("traffic-sign")   # the segmenter's channel of signs


# colours the plots, the web map and the QGIS styles draw them in
SIGN_COLOURS_HEX = {"red": "#d62728", "blue": "#1f57b4", "yellow": "#e6b800", "white": "#7f7f7f"}
CHANGE_MARKERS = {"added": ("P", "#2ca02c"), "removed": ("X", "#d62728"), "replaced": ("D", "#9467bd"),
                  "moved": ("*", "#ff7f0e")}   # matplotlib marker and colour of each change type
SEG_COLOURS_HEX = {"road": "#bbbbbb", "building": "#c49c94", "vegetation": "#98df8a", "sky": "#aec7e8",
                   "pole": "#222222", "traffic-sign": "#ff00ff", "vehicle": "#17becf", "other": "#dddddd"}

# The 43 classes of the German benchmarks (GTSRB, GTSDB; ids as in their gt.txt) in Mapillary's
# taxonomy. Where a class is one of the paper's 24, the name is the same string, so a real German
# 30 limit and the synthetic one are one class of the map.
GTSRB_CLASSES = {
    0: "regulatory--maximum-speed-limit-20--g1",
    1: "regulatory--maximum-speed-limit-30--g1",
    2: "regulatory--maximum-speed-limit-50--g1",
    3: "regulatory--maximum-speed-limit-60--g1",
    4: "regulatory--maximum-speed-limit-70--g1",
    5: "regulatory--maximum-speed-limit-80--g1",
    6: "regulatory--end-of-maximum-speed-limit-80--g1",
    7: "regulatory--maximum-speed-limit-100--g1",
    8: "regulatory--maximum-speed-limit-120--g1",
    9: "regulatory--no-overtaking--g2",
    10: "regulatory--no-overtaking-by-heavy-goods-vehicles--g1",
    11: "warning--crossroads-with-priority-to-the-right--g1",
    12: "regulatory--priority-road--g4",
    13: "regulatory--yield--g1",
    14: "regulatory--stop--g1",
    15: "regulatory--road-closed-to-vehicles--g3",
    16: "regulatory--no-heavy-goods-vehicles--g2",
    17: "regulatory--no-entry--g1",
    18: "warning--other-danger--g1",
    19: "warning--curve-left--g2",
    20: "warning--curve-right--g2",
    21: "warning--double-curve-first-left--g2",
    22: "warning--uneven-road--g2",
    23: "warning--slippery-road-surface--g1",
    24: "warning--road-narrows-right--g1",
    25: "warning--roadworks--g1",
    26: "warning--traffic-signals--g3",
    27: "warning--pedestrians-crossing--g4",
    28: "warning--children--g2",
    29: "warning--bicycles-crossing--g2",
    30: "warning--icy-road--g1",
    31: "warning--wild-animals--g4",
    32: "regulatory--end-of-prohibition--g1",
    33: "regulatory--turn-right-ahead--g1",
    34: "regulatory--turn-left-ahead--g1",
    35: "regulatory--go-straight--g1",
    36: "regulatory--go-straight-or-turn-right--g1",
    37: "regulatory--go-straight-or-turn-left--g1",
    38: "regulatory--keep-right--g1",
    39: "regulatory--keep-left--g1",
    40: "regulatory--roundabout--g1",
    41: "regulatory--end-of-no-overtaking--g1",
    42: "regulatory--end-of-no-overtaking-by-heavy-goods-vehicles--g1",
}

# a sign whose class the detector does not know: never a wrong name
OTHER_SIGN = "other-sign"

# every class a layer may hold: the paper's, then the German benchmarks' not among them, then other-sign
MAP_CLASSES = SIGN_CLASSES + [c for c in GTSRB_CLASSES.values() if c not in SIGN_CLASSES] + [OTHER_SIGN]

for _c in MAP_CLASSES[len(SIGN_CLASSES):]:
    # the German signs by their look: blue mandatory discs, yellow priority diamond, grey end-of signs
    SIGN_COLORS[_c] = ("blue" if any(k in _c for k in ("turn-", "go-straight", "keep-", "roundabout"))
                       else "yellow" if "priority-road" in _c
                       else "white" if "end-of" in _c or _c == OTHER_SIGN else "red")


def face_aspect(sign_class):
    """A sign face's width over its height, seen head on: 2/sqrt(3) for the triangles (warning signs, yield),
    1 for the discs, octagon, squares and diamond of every other class of the map; None for the plates
    (``complementary--``: a delineator is tall, a one-way arrow wide) and other-sign, of no one shape.
    A vertical plate seen off its axis only narrows, so its box is no wider than this."""
    if sign_class == OTHER_SIGN or str(sign_class).startswith("complementary--"):
        return None
    if str(sign_class).startswith("warning--") or "--yield--" in str(sign_class):
        return 2 / 3 ** 0.5
    return 1.0


def map_class(name):
    """A class name as the map keeps it: a known Mapillary name, a GTSRB id (int or digit string),
    or anything else as other-sign."""
    if isinstance(name, (int,)) or (isinstance(name, str) and name.isdigit()):
        return GTSRB_CLASSES.get(int(name), OTHER_SIGN)
    return name if name in MAP_CLASSES else OTHER_SIGN


def short_name(sign_class):
    """A label for a map: the name part of ``category--name--gN``, or the whole name (``other-sign``)."""
    parts = str(sign_class).split("--")
    return parts[1] if len(parts) >= 2 else parts[0]


# the detector's outputs: every map class and one for "no sign here"
BACKGROUND = "background"
DET_CLASSES = MAP_CLASSES + [BACKGROUND]
