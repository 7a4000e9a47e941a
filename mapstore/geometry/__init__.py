"""Geometry: structure from motion (sfm), registration of later frames (registration), triangulation, change joins."""
