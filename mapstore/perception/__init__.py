"""Perception: the networks (nets), segmenter, detector, 3D localizer, tracking across frames, training, datasets."""
