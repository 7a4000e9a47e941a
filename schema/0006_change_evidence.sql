-- Evidence for change events, and the localization uncertainty of observations.

-- expected position error of an observation (m): the radius of its cautionary area
ALTER TABLE realtime_observations ADD COLUMN expected_error_m REAL;

-- One row a drive that spoke to a change: supports (saw it again) or contradicts.
-- promote counts distinct vehicles and days of the supporting rows.
CREATE TABLE change_evidence (
  fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
  feature_id INTEGER NOT NULL,
  v_added INTEGER NOT NULL REFERENCES versions(id),
  v_removed INTEGER REFERENCES versions(id),
  change_feature_id INTEGER NOT NULL,
  drive TEXT NOT NULL,
  vehicle TEXT,
  day TEXT,
  verdict TEXT NOT NULL CHECK (verdict IN ('supports', 'contradicts')),
  observation_id INTEGER,
  distance REAL
);

INSERT INTO mapstore_layers VALUES
 ('change_evidence', 'temporary', 'which drives supported or contradicted each change');

INSERT INTO gpkg_contents (table_name, data_type, identifier, description) VALUES
 ('change_evidence', 'attributes', 'change_evidence', 'change evidence (all versions)');
