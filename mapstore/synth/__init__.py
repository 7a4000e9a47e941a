"""The synthetic street world with known truth (mapstore synth): scene, textures, render, drive, writers, world."""
