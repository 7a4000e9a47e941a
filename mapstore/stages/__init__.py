"""The pipeline's stages, one module each.

``run(store, ...) -> report`` writes one version and never sees a world's truth.
"""
