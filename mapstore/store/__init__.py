"""The store: one OGC GeoPackage, every layer a versioned table (gpkg, Store and its stages, migrations, blobs, styles)."""

from mapstore.store.store import Store, Writer

__all__ = ["Store", "Writer"]
