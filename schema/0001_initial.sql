-- mapstore schema 0001: the GeoPackage core, the version history, and the four
-- layers of the map (geometric, semantic, real-time, temporary) with the drives
-- and frames they are built from.
--
-- Every mapstore table is versioned the same way: a row is one state of one
-- feature (feature_id), alive from version v_added until v_removed (NULL while
-- current). A view <table>_current shows the current state; both are
-- registered in gpkg_contents so QGIS lists them. The migration runner adds
-- the R-tree index to every registered geometry column of a table.

-- GeoPackage core (OGC 12-128r18, GeoPackage 1.3) -----------------------------
CREATE TABLE gpkg_spatial_ref_sys (
  srs_name TEXT NOT NULL,
  srs_id INTEGER NOT NULL PRIMARY KEY,
  organization TEXT NOT NULL,
  organization_coordsys_id INTEGER NOT NULL,
  definition TEXT NOT NULL,
  description TEXT
);
INSERT INTO gpkg_spatial_ref_sys VALUES
 ('Undefined cartesian SRS', -1, 'NONE', -1, 'undefined', 'undefined cartesian coordinate reference system'),
 ('Undefined geographic SRS', 0, 'NONE', 0, 'undefined', 'undefined geographic coordinate reference system'),
 ('WGS 84 geodetic', 4326, 'EPSG', 4326,
  'GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563,AUTHORITY["EPSG","7030"]],AUTHORITY["EPSG","6326"]],PRIMEM["Greenwich",0,AUTHORITY["EPSG","8901"]],UNIT["degree",0.0174532925199433,AUTHORITY["EPSG","9122"]],AXIS["Latitude",NORTH],AXIS["Longitude",EAST],AUTHORITY["EPSG","4326"]]',
  'longitude/latitude coordinates in decimal degrees on the WGS 84 spheroid');

CREATE TABLE gpkg_contents (
  table_name TEXT NOT NULL PRIMARY KEY,
  data_type TEXT NOT NULL,
  identifier TEXT UNIQUE,
  description TEXT DEFAULT '',
  last_change DATETIME NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ','now')),
  min_x DOUBLE, min_y DOUBLE, max_x DOUBLE, max_y DOUBLE,
  srs_id INTEGER,
  CONSTRAINT fk_gc_r_srs_id FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys(srs_id)
);

CREATE TABLE gpkg_geometry_columns (
  table_name TEXT NOT NULL,
  column_name TEXT NOT NULL,
  geometry_type_name TEXT NOT NULL,
  srs_id INTEGER NOT NULL,
  z TINYINT NOT NULL,
  m TINYINT NOT NULL,
  CONSTRAINT pk_geom_cols PRIMARY KEY (table_name, column_name),
  CONSTRAINT uk_gc_table_name UNIQUE (table_name),
  CONSTRAINT fk_gc_tn FOREIGN KEY (table_name) REFERENCES gpkg_contents(table_name),
  CONSTRAINT fk_gc_srs FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys (srs_id)
);

CREATE TABLE gpkg_extensions (
  table_name TEXT,
  column_name TEXT,
  extension_name TEXT NOT NULL,
  definition TEXT NOT NULL,
  scope TEXT NOT NULL,
  CONSTRAINT ge_tce UNIQUE (table_name, column_name, extension_name)
);

-- mapstore bookkeeping ----------------------------------------------------------
-- One row a stage run. Version 0 is the empty store written by `mapstore init`.
CREATE TABLE versions (
  id INTEGER PRIMARY KEY NOT NULL,
  created_utc TEXT NOT NULL,
  command TEXT NOT NULL,
  params TEXT NOT NULL DEFAULT '{}',
  parent INTEGER REFERENCES versions(id),
  report TEXT NOT NULL DEFAULT '{}'
);
INSERT INTO gpkg_contents (table_name, data_type, identifier, description)
VALUES ('versions', 'attributes', 'versions', 'mapstore version history: one row a stage run');

-- The versioned tables and what they hold (read by the library, not by users).
CREATE TABLE mapstore_layers (
  table_name TEXT PRIMARY KEY NOT NULL,
  layer_group TEXT NOT NULL,
  description TEXT NOT NULL
);

-- Geometric layer -------------------------------------------------------------
CREATE TABLE geometric_cameras (
  fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
  feature_id INTEGER NOT NULL,
  v_added INTEGER NOT NULL REFERENCES versions(id),
  v_removed INTEGER REFERENCES versions(id),
  geom POINT,
  drive TEXT NOT NULL,
  image TEXT NOT NULL,
  frame_time TEXT,
  qw REAL, qx REAL, qy REAL, qz REAL,   -- rotation camera-from-local (COLMAP convention)
  heading_deg REAL,                     -- viewing direction, degrees clockwise from north
  camera_model TEXT,
  width INTEGER, height INTEGER,
  focal_px REAL,
  params TEXT,                          -- intrinsics as JSON (COLMAP camera params)
  local_x REAL, local_y REAL, local_z REAL,  -- centre in the store's local ENU frame (metres)
  n_points INTEGER
);

CREATE TABLE geometric_points (
  fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
  feature_id INTEGER NOT NULL,
  v_added INTEGER NOT NULL REFERENCES versions(id),
  v_removed INTEGER REFERENCES versions(id),
  geom POINT,
  color_r INTEGER, color_g INTEGER, color_b INTEGER,
  error REAL,                           -- mean reprojection error, pixels
  track_length INTEGER,
  semantic_class TEXT,
  sign_class TEXT,
  local_x REAL, local_y REAL, local_z REAL
);

-- Semantic layer --------------------------------------------------------------
CREATE TABLE semantic_signs (
  fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
  feature_id INTEGER NOT NULL,
  v_added INTEGER NOT NULL REFERENCES versions(id),
  v_removed INTEGER REFERENCES versions(id),
  geom POINT,
  sign_class TEXT NOT NULL,             -- Mapillary taxonomy, e.g. regulatory--stop--g1
  color TEXT,
  date_detected TEXT,
  confidence REAL,
  evidence_count INTEGER,
  n_points INTEGER,
  n_images INTEGER,
  source TEXT                           -- build-map or promote
);

-- Temporary layer: the current belief ------------------------------------------
CREATE TABLE temporary_signs (
  fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
  feature_id INTEGER NOT NULL,
  v_added INTEGER NOT NULL REFERENCES versions(id),
  v_removed INTEGER REFERENCES versions(id),
  geom POINT,
  sign_class TEXT NOT NULL,
  status TEXT NOT NULL,                 -- confirmed, pending_added, pending_removed, ...
  semantic_feature_id INTEGER,
  evidence_count INTEGER,
  n_vehicles INTEGER,
  n_days INTEGER,
  first_seen TEXT,
  last_seen TEXT,
  change_feature_id INTEGER
);

-- Real-time layer -------------------------------------------------------------
CREATE TABLE realtime_observations (
  fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
  feature_id INTEGER NOT NULL,
  v_added INTEGER NOT NULL REFERENCES versions(id),
  v_removed INTEGER REFERENCES versions(id),
  geom POINT,
  drive TEXT NOT NULL,
  vehicle TEXT,
  time TEXT,
  sign_class TEXT NOT NULL,
  score REAL,
  camera_distance REAL,
  method TEXT,
  n_frames INTEGER,
  distance_min REAL,
  distance_max REAL
);

-- Change events ---------------------------------------------------------------
CREATE TABLE changes (
  fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
  feature_id INTEGER NOT NULL,
  v_added INTEGER NOT NULL REFERENCES versions(id),
  v_removed INTEGER REFERENCES versions(id),
  geom POINT,
  change_type TEXT NOT NULL CHECK (change_type IN ('added', 'removed', 'replaced', 'moved')),
  status TEXT NOT NULL CHECK (status IN ('pending', 'permanent', 'rejected')),
  sign_class TEXT,
  old_class TEXT,
  from_lon REAL,
  from_lat REAL,
  distance REAL,
  drive TEXT,
  vehicle TEXT,
  day TEXT,
  evidence_count INTEGER,
  n_vehicles INTEGER,
  n_days INTEGER,
  first_seen TEXT,
  last_seen TEXT,
  semantic_feature_id INTEGER
);

-- Drives and frames -----------------------------------------------------------
CREATE TABLE drives (
  fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
  feature_id INTEGER NOT NULL,
  v_added INTEGER NOT NULL REFERENCES versions(id),
  v_removed INTEGER REFERENCES versions(id),
  drive TEXT NOT NULL,
  vehicle TEXT NOT NULL,
  camera TEXT,
  source TEXT,
  gps_source TEXT,
  start_time TEXT,
  end_time TEXT,
  fps REAL,
  n_frames INTEGER,
  n_dropped INTEGER,
  width INTEGER,
  height INTEGER,
  frames_dir TEXT                       -- relative to the store's folder
);

CREATE TABLE frames (
  fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
  feature_id INTEGER NOT NULL,
  v_added INTEGER NOT NULL REFERENCES versions(id),
  v_removed INTEGER REFERENCES versions(id),
  geom POINT,                           -- GPS position interpolated at the frame's time
  drive TEXT NOT NULL,
  frame_index INTEGER NOT NULL,
  time TEXT NOT NULL,                   -- ISO 8601 UTC
  image TEXT NOT NULL,                  -- relative to the store's folder
  speed_mps REAL,
  heading_deg REAL
);

INSERT INTO mapstore_layers VALUES
 ('geometric_cameras', 'geometric', 'reference camera centres of the SfM model'),
 ('geometric_points', 'geometric', 'sparse 3D points of the SfM model'),
 ('semantic_signs', 'semantic', 'traffic signs of the map'),
 ('temporary_signs', 'temporary', 'the current belief: signs with their status'),
 ('realtime_observations', 'realtime', 'sign observations of later drives'),
 ('changes', 'temporary', 'change events'),
 ('drives', 'drives', 'ingested drives'),
 ('frames', 'drives', 'ingested frames with their GPS positions');

INSERT INTO gpkg_contents (table_name, data_type, identifier, description, srs_id) VALUES
 ('geometric_cameras', 'features', 'geometric_cameras', 'reference camera centres (all versions)', 4326),
 ('geometric_points', 'features', 'geometric_points', 'sparse 3D points (all versions)', 4326),
 ('semantic_signs', 'features', 'semantic_signs', 'traffic signs (all versions)', 4326),
 ('temporary_signs', 'features', 'temporary_signs', 'current belief (all versions)', 4326),
 ('realtime_observations', 'features', 'realtime_observations', 'sign observations (all versions)', 4326),
 ('changes', 'features', 'changes', 'change events (all versions)', 4326),
 ('frames', 'features', 'frames', 'frames (all versions)', 4326);
INSERT INTO gpkg_contents (table_name, data_type, identifier, description) VALUES
 ('drives', 'attributes', 'drives', 'drives (all versions)');

INSERT INTO gpkg_geometry_columns VALUES
 ('geometric_cameras', 'geom', 'POINT', 4326, 1, 0),
 ('geometric_points', 'geom', 'POINT', 4326, 1, 0),
 ('semantic_signs', 'geom', 'POINT', 4326, 1, 0),
 ('temporary_signs', 'geom', 'POINT', 4326, 1, 0),
 ('realtime_observations', 'geom', 'POINT', 4326, 1, 0),
 ('changes', 'geom', 'POINT', 4326, 1, 0),
 ('frames', 'geom', 'POINT', 4326, 1, 0);
