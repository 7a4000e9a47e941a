-- mapstore schema 0003: what later drives need to register into the SfM model,
-- kept in the store itself: the COLMAP model (its binary files) with the
-- local frame it lives in, and each reference image's triangulated keypoints
-- with their SIFT descriptors and 3D point ids (the 2D-3D links).
-- Arrays are NumPy .npy bytes, read back with allow_pickle=False.

CREATE TABLE geometric_models (
  fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
  feature_id INTEGER NOT NULL,
  v_added INTEGER NOT NULL REFERENCES versions(id),
  v_removed INTEGER REFERENCES versions(id),
  drives TEXT NOT NULL,                 -- JSON list of the drives in the model
  origin_lon REAL NOT NULL,             -- the local east-north-up frame's origin (WGS84)
  origin_lat REAL NOT NULL,
  origin_h REAL NOT NULL,
  model_to_local TEXT NOT NULL,         -- JSON 3x4 similarity applied to the COLMAP model
  cameras_bin BLOB NOT NULL,            -- COLMAP cameras.bin, images.bin, points3D.bin (local frame)
  images_bin BLOB NOT NULL,
  points3d_bin BLOB NOT NULL,
  frames_bin BLOB,                      -- COLMAP 3.10+ frames.bin and rigs.bin where written
  rigs_bin BLOB,
  report TEXT
);

CREATE TABLE reference_features (
  fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
  feature_id INTEGER NOT NULL,
  v_added INTEGER NOT NULL REFERENCES versions(id),
  v_removed INTEGER REFERENCES versions(id),
  image TEXT NOT NULL,
  drive TEXT NOT NULL,
  camera_params TEXT,                   -- JSON: model, width, height, params
  keypoints BLOB NOT NULL,              -- float32 (N, 2) pixel coordinates
  descriptors BLOB NOT NULL,            -- uint8 (N, 128) SIFT
  point3d_ids BLOB NOT NULL             -- int64 (N,) ids in the stored COLMAP model
);

INSERT INTO mapstore_layers VALUES
 ('geometric_models', 'geometric', 'the COLMAP model and its local frame'),
 ('reference_features', 'geometric', 'triangulated keypoints and descriptors of reference images');

INSERT INTO gpkg_contents (table_name, data_type, identifier, description) VALUES
 ('geometric_models', 'attributes', 'geometric_models', 'COLMAP models (all versions)'),
 ('reference_features', 'attributes', 'reference_features', 'reference image features (all versions)');
