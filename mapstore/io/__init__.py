"""What comes in: GPS tracks (io.gps), videos and image folders (io.video), the frames they become (io.frames), and the
GTSRB layout of labelled sign crops (io.gtsrb)."""
