-- mapstore schema 0011: the sign gate support of each detection, as detect measured it.
--
-- A segmenter whose card holds a calibrated sign gate (the shipped real one) segments
-- a window around each detected box as well as the whole frame, since a far sign is
-- too few cells of the whole frame to be called sign. detect stores the larger share
-- here, and build-map and observe gate on it. NULL: the segmenter has no windowed
-- gate, and the stages read the share from the stored frame maps as before.
ALTER TABLE frame_detections ADD COLUMN sign_support REAL;
