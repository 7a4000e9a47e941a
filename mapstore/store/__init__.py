"""The store: one OGC GeoPackage, every layer a versioned table.

gpkg (the OGC encoding), store (Store and its stages), migrations, writer, arrow_read, blobs, styles.
"""
