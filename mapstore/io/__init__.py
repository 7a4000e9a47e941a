"""What comes in: GPS tracks (io.gps), videos and image folders (io.video), and the frames they become (io.frames)."""
