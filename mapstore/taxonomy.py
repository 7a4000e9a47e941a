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

# the detector's outputs: the sign classes and one for "no sign here"
BACKGROUND = "background"
DET_CLASSES = SIGN_CLASSES + [BACKGROUND]
