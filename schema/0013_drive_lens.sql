-- mapstore schema 0013: the focal length a drive's video file gives (its metadata's 35 mm
-- equivalent focal length), which reconstruct starts from instead of searching for one.
-- NULL: the file gives none (or ExifTool is not installed), and the focal search runs.
ALTER TABLE drives ADD COLUMN focal_px REAL;           -- at the ingested frames' size
ALTER TABLE drives ADD COLUMN focal_source TEXT;       -- the tags it came from, and the camera
