-- mapstore schema 0004: per-frame sign detections and semantic segmentation of
-- ingested drives (steps A.2.1 and A.2.2), written by `mapstore detect`.

CREATE TABLE frame_detections (
  fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
  feature_id INTEGER NOT NULL,
  v_added INTEGER NOT NULL REFERENCES versions(id),
  v_removed INTEGER REFERENCES versions(id),
  drive TEXT NOT NULL,
  frame_index INTEGER NOT NULL,
  image TEXT NOT NULL,
  sign_class TEXT NOT NULL,
  score REAL NOT NULL,
  box_x0 REAL, box_y0 REAL, box_x1 REAL, box_y1 REAL,   -- frame pixels
  model TEXT
);

CREATE TABLE frame_segmentations (
  fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
  feature_id INTEGER NOT NULL,
  v_added INTEGER NOT NULL REFERENCES versions(id),
  v_removed INTEGER REFERENCES versions(id),
  drive TEXT NOT NULL,
  frame_index INTEGER NOT NULL,
  image TEXT NOT NULL,
  classes TEXT NOT NULL,                -- JSON list, the order of the probability planes
  width INTEGER NOT NULL,               -- of the probability maps
  height INTEGER NOT NULL,
  probs BLOB NOT NULL                   -- zlib-compressed .npy uint8 (C, H, W), probability x 255
);

INSERT INTO mapstore_layers VALUES
 ('frame_detections', 'semantic', 'traffic-sign detections per frame'),
 ('frame_segmentations', 'semantic', 'class probability maps per frame, at reduced resolution');

INSERT INTO gpkg_contents (table_name, data_type, identifier, description) VALUES
 ('frame_detections', 'attributes', 'frame_detections', 'sign detections (all versions)'),
 ('frame_segmentations', 'attributes', 'frame_segmentations', 'segmentation maps (all versions)');
