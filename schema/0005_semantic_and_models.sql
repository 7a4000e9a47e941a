-- How each map sign was localized, and models trained from the store itself.

-- points: K-means cluster of labelled SfM points; triangulated: box centres of a
-- detection track (a sign whose face gave SfM no labelled points); promoted: a change
ALTER TABLE semantic_signs ADD COLUMN method TEXT;

-- Weights trained on this store's own geometric layer (the 3D localization
-- network). safetensors only: a model file is data, never code.
CREATE TABLE store_models (
  fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
  feature_id INTEGER NOT NULL,
  v_added INTEGER NOT NULL REFERENCES versions(id),
  v_removed INTEGER REFERENCES versions(id),
  name TEXT NOT NULL,                   -- e.g. localizer
  weights BLOB NOT NULL,                -- safetensors bytes
  card TEXT NOT NULL                    -- JSON: architecture, training set, evaluation
);

INSERT INTO mapstore_layers VALUES
 ('store_models', 'realtime', 'models trained on this store (the 3D localization network)');

INSERT INTO gpkg_contents (table_name, data_type, identifier, description) VALUES
 ('store_models', 'attributes', 'store_models', 'trained models (all versions)');
