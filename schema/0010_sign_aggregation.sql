-- mapstore schema 0010: every observation that matches a map sign refines it.
--
-- detect-changes keeps each confirmation of a map sign in sign_observations,
-- and moves the sign to the robust weighted mean of everything seen of it: the
-- position the map first gave it (source 'map') and the observation of every drive
-- (source 'drive'), each weighted by its expected error.

-- n_observations: observations of drives that matched the sign, last_seen: the
-- day of the last of them, position_error_m: the expected error of its position
ALTER TABLE semantic_signs ADD COLUMN n_observations INTEGER;
ALTER TABLE semantic_signs ADD COLUMN last_seen TEXT;
ALTER TABLE semantic_signs ADD COLUMN position_error_m REAL;

-- feature_id and v_added may be NULL for a row another client adds (schema 0009):
-- the edit triggers fill them in
CREATE TABLE sign_observations (
  fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
  feature_id INTEGER,
  v_added INTEGER REFERENCES versions(id),
  v_removed INTEGER REFERENCES versions(id),
  semantic_feature_id INTEGER NOT NULL,
  source TEXT NOT NULL CHECK (source IN ('map', 'drive')),
  drive TEXT,
  vehicle TEXT,
  day TEXT,
  observation_id INTEGER,
  sign_class TEXT,
  lon REAL, lat REAL, h REAL,
  expected_error_m REAL,
  n_frames INTEGER,
  distance REAL                                                    -- from the position before it (m)
);

INSERT INTO mapstore_layers VALUES
 ('sign_observations', 'semantic', 'the observations that refined each map sign');

INSERT INTO gpkg_contents (table_name, data_type, identifier, description) VALUES
 ('sign_observations', 'attributes', 'sign_observations', 'sign observations (all versions)');

-- promote tallies the evidence of each pending change, detect-changes reads the
-- observations of the signs a drive confirmed: both look rows up by these
CREATE INDEX idx_change_evidence_change ON change_evidence(change_feature_id);
CREATE INDEX idx_sign_observations_sign ON sign_observations(semantic_feature_id);
