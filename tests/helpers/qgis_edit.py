"""Edit a store's layer in QGIS (headless), as a map editor would: move one feature, change an attribute of
another, delete a third and add one, then save.

Run with Debian's python3 (which has the qgis module):
    QT_QPA_PLATFORM=offscreen /usr/bin/python3 qgis_edit.py STORE LAYER MOVE_ID RETYPE_ID DELETE_ID NEW_CLASS
(ids are feature_id values). Prints one JSON object: whether the layer was editable and saved, and QGIS's
commit errors.
"""

import json
import sys

from qgis.core import QgsApplication, QgsFeature, QgsGeometry, QgsPoint, QgsVectorLayer

path, layer, move_id, retype_id, delete_id, new_class = sys.argv[1:7]
app = QgsApplication([], False)
app.initQgis()
lyr = QgsVectorLayer(f"{path}|layername={layer}", layer, "ogr")   # the map now, as a user adds it
out = {"valid": lyr.isValid(),
       "can_edit": bool(lyr.dataProvider().capabilities() & lyr.dataProvider().ChangeAttributeValues)}
by_id = {f["feature_id"]: f for f in lyr.getFeatures()}
lyr.startEditing()
f = by_id[int(move_id)]
p = f.geometry().constGet()
moved = QgsPoint(p.x() + 0.0001, p.y() + 0.00005, p.z())
out["moved_to"] = [moved.x(), moved.y()]
lyr.changeGeometry(f.id(), QgsGeometry(moved))
f = by_id[int(retype_id)]
lyr.changeAttributeValue(f.id(), lyr.fields().indexOf("sign_class"), new_class)
lyr.deleteFeature(by_id[int(delete_id)].id())
new = QgsFeature(lyr.fields())
new.setGeometry(QgsGeometry(QgsPoint(13.3995, 52.4995, 41.0)))
new["sign_class"] = "warning--children--g2"
new["source"] = "qgis"
lyr.addFeature(new)
out["saved"] = lyr.commitChanges()
out["errors"] = lyr.commitErrors()
print(json.dumps(out))
app.exitQgis()
