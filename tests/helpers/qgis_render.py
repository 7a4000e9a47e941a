"""Open a store in QGIS (headless), list its layers and render them to a PNG.

Run with Debian's python3 (which has the qgis module):
    QT_QPA_PLATFORM=offscreen /usr/bin/python3 qgis_render.py STORE OUT.png
Prints one JSON object: {layer name: {"valid": bool, "features": n, "geometry": type, ...}}; a
layer of the map now (a layer's own name, or its ``_current`` view) also has "drawn", the features its
iterator yields. The layers drawn are those of the plain names, the ones a user opens.
"""

import json
import os
import sys

from qgis.core import (
    QgsApplication,
    QgsMapRendererSequentialJob,
    QgsMapSettings,
    QgsProviderRegistry,
    QgsRectangle,
    QgsVectorLayer,
    QgsWkbTypes,
)
from qgis.PyQt.QtCore import QSize
from qgis.PyQt.QtGui import QColor

path, out = sys.argv[1], sys.argv[2]
app = QgsApplication([], False)
app.initQgis()
meta = QgsProviderRegistry.instance().providerMetadata("ogr")
result = {}
layers = []
for sub in meta.querySublayers(path):
    name = sub.name()
    lyr = QgsVectorLayer(f"{path}|layername={name}", name, "ogr")
    result[name] = {
        "valid": lyr.isValid(),
        "features": lyr.featureCount(),
        "geometry": QgsWkbTypes.displayString(lyr.wkbType()),
        "crs": lyr.crs().authid(),
        # the default style QGIS took from the GeoPackage's layer_styles table
        "renderer": lyr.renderer().type() if lyr.isValid() and lyr.isSpatial() else None,
        "categories": len(lyr.renderer().categories()) if lyr.isValid() and lyr.isSpatial()
        and hasattr(lyr.renderer(), "categories") else 0,
    }
    if lyr.isValid() and lyr.isSpatial() and not name.endswith("_history"):
        # the features QGIS's iterator yields: what a user sees drawn, beside the count it reports
        result[name]["drawn"] = sum(1 for _ in lyr.getFeatures())
        if not name.endswith("_current"):
            layers.append(lyr)
settings = QgsMapSettings()
settings.setLayers(layers)
settings.setOutputSize(QSize(800, 600))
settings.setBackgroundColor(QColor(255, 255, 255))
extent = QgsRectangle()
for lyr in layers:
    if lyr.featureCount():
        extent.combineExtentWith(lyr.extent())
if extent.isEmpty():
    extent = QgsRectangle(-1, -1, 1, 1)
extent.scale(1.2)
settings.setExtent(extent)
job = QgsMapRendererSequentialJob(settings)
job.start()
job.waitForFinished()
job.renderedImage().save(out, "png")
print(json.dumps(result), flush=True)
# QGIS 3.22 can crash while tearing itself down headless; the work is done and
# printed, so leave without running its exit handlers.
os._exit(0)
