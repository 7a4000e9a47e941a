-- mapstore schema 0009: edits from any client become versions. A map editor
-- changes a layer in QGIS, with ogr2ogr/ogrinfo -sql, fiona or plain SQLite,
-- through its <layer>_current view or the layer's own table. Triggers on every
-- layer (written in Python, mapstore/store/edits.py, since they are derived
-- from each layer's columns) record the state each edited row had at the last
-- version in mapstore_edits_<layer>; the next time mapstore opens the store
-- those edits become one version (command 'edit') with the usual v_added /
-- v_removed rows, before any stage reads or writes. The triggers refuse edits
-- that would break the versioning (fid, feature_id, v_added, v_removed) and
-- leave rows of history as they are. Layers' feature_id and v_added lose their
-- NOT NULL (store._ids_optional): a feature QGIS adds to a table has neither,
-- and the triggers give it both.
--
-- mapstore's own writes hold a row in mapstore_writing for the length of their
-- transaction, so the triggers let them through; the row never outlives the
-- transaction, so no other client ever sees it.
CREATE TABLE mapstore_writing (
  command TEXT NOT NULL
);
