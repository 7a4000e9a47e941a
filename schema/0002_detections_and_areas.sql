-- mapstore schema 0002: per-frame sign detections of the real-time layer, and
-- the cautionary areas around change events.

CREATE TABLE realtime_detections (
  fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
  feature_id INTEGER NOT NULL,
  v_added INTEGER NOT NULL REFERENCES versions(id),
  v_removed INTEGER REFERENCES versions(id),
  geom POINT,                           -- the detection's world position, P = R^T B + C
  drive TEXT NOT NULL,
  frame_index INTEGER,
  time TEXT,
  sign_class TEXT NOT NULL,
  score REAL,
  box_x0 REAL, box_y0 REAL, box_x1 REAL, box_y1 REAL,
  camera_distance REAL,
  cam_lon REAL, cam_lat REAL, cam_height REAL,
  qw REAL, qx REAL, qy REAL, qz REAL,
  pose_method TEXT,
  observation_id INTEGER
);

CREATE TABLE cautionary_areas (
  fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
  feature_id INTEGER NOT NULL,
  v_added INTEGER NOT NULL REFERENCES versions(id),
  v_removed INTEGER REFERENCES versions(id),
  geom POLYGON,
  change_feature_id INTEGER,
  change_type TEXT,
  status TEXT,
  sign_class TEXT,
  radius_m REAL
);

INSERT INTO mapstore_layers VALUES
 ('realtime_detections', 'realtime', 'per-frame sign detections with their camera poses'),
 ('cautionary_areas', 'temporary', 'areas of uncertainty around change events');

INSERT INTO gpkg_contents (table_name, data_type, identifier, description, srs_id) VALUES
 ('realtime_detections', 'features', 'realtime_detections', 'per-frame detections (all versions)', 4326),
 ('cautionary_areas', 'features', 'cautionary_areas', 'cautionary areas (all versions)', 4326);

INSERT INTO gpkg_geometry_columns VALUES
 ('realtime_detections', 'geom', 'POINT', 4326, 1, 0),
 ('cautionary_areas', 'geom', 'POLYGON', 4326, 0, 0);
