"""The store: one OGC GeoPackage, every layer a versioned table (gpkg, store: Store and its stages and migrations, blobs, styles)."""
