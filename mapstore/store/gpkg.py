"""Everything about the OGC GeoPackage encoding, in one place.

GeoPackage binary geometries (a small header, then ISO WKB), the R-tree spatial
index extension with the spec's triggers, and the SQL functions those triggers
call. GDAL and QGIS register the ST_* functions themselves; a plain sqlite3
connection does not, so every connection mapstore opens registers them here.
"""

import re
import sqlite3
import struct

import numpy as np
import shapely

GPKG_APPLICATION_ID = 0x47504B47  # "GPKG"


GPKG_USER_VERSION = 10300  # the spec's version (1.3.0), not mapstore's


SQLITE_MAGIC = b"SQLite format 3\x00"


WGS84 = 4326


_IDENT = re.compile(r"^[a-z_][a-z0-9_]*$")


# envelope indicator -> number of doubles in the header envelope
_ENVELOPE_DOUBLES = {0: 0, 1: 4, 2: 6, 3: 6, 4: 8}


def check_identifier(name):
    """Return ``name`` if it is a plain lower-case SQL identifier, else raise ValueError.

    Every table or column name that mapstore puts into SQL text passes here
    first, and is also checked against the schema by the caller.
    """
    if not isinstance(name, str) or not _IDENT.match(name):
        raise ValueError(f"not a valid identifier: {name!r}")
    return name


def ddl(template, **identifiers):
    """SQL text for a statement whose table and column names are ``identifiers``, each checked first.

    SQLite binds values, not names; this is the one place where names enter SQL
    text, and only names that pass :func:`check_identifier`.
    """
    return template.format(**{k: check_identifier(v) for k, v in identifiers.items()})


def read_header(path):
    """Return (is_sqlite, application_id, user_version) read from the file's first 100 bytes.

    Reading the header directly, rather than through SQLite, guarantees that a
    file we refuse is never touched (no journal, no lock, no rollback).
    """
    with open(path, "rb") as f:
        head = f.read(100)
    if len(head) < 100 or not head.startswith(SQLITE_MAGIC):
        return False, None, None
    user_version = struct.unpack(">I", head[60:64])[0]
    application_id = struct.unpack(">I", head[68:72])[0]
    return True, application_id, user_version


def in_wal_mode(path):
    """Whether the SQLite file is in WAL mode now (its header's format versions, bytes 18 and 19, are 2):
    QGIS puts a GeoPackage in WAL mode while a user edits it and back when it closes it."""
    with open(path, "rb") as f:
        head = f.read(20)
    return len(head) == 20 and head.startswith(SQLITE_MAGIC) and (head[18] == 2 or head[19] == 2)


def encode(geoms, srs_id=WGS84, z=False):
    """Encode an array of shapely geometries as GeoPackage binary blobs.

    Each blob carries an XY envelope so the R-tree triggers need no WKB parse.
    ``None`` stays ``None`` (a NULL geometry).
    """
    geoms = np.asarray(geoms, dtype=object)
    out = [None] * len(geoms)
    if len(geoms) == 0:
        return out
    present = np.array([g is not None for g in geoms])
    if not present.any():
        return out
    g = geoms[present]
    has_z = shapely.has_z(g)
    if z and not has_z.all():
        g = shapely.force_3d(g, z=0.0)
    elif not z and has_z.any():
        g = shapely.force_2d(g)
    wkbs = shapely.to_wkb(g, output_dimension=3 if z else 2, flavor="iso", byte_order=1)
    bounds = shapely.bounds(g)
    empty = shapely.is_empty(g)
    # every header at once (numpy packs them; a struct.pack a row was most of the time)
    head = np.zeros(len(g), dtype=_HEAD_ENV)
    head["magic"], head["flags"], head["srs_id"] = b"GP", 0b00000011, srs_id
    head["env"] = bounds[:, [0, 2, 1, 3]]
    raw = head.tobytes()
    size = _HEAD_ENV.itemsize
    empty_head = _HEAD_EMPTY.pack(b"GP", 0, 0b00010001, srs_id)
    for k, (i, wkb) in enumerate(zip(np.flatnonzero(present).tolist(), wkbs)):
        out[i] = (empty_head if empty[k] else raw[k * size:(k + 1) * size]) + wkb
    return out


_HEAD_ENV = np.dtype([("magic", "S2"), ("version", "u1"), ("flags", "u1"), ("srs_id", "<i4"), ("env", "<f8", 4)])
_HEAD_EMPTY = struct.Struct("<2sBBi")


def _split(blob):
    """Return (flags, envelope tuple or None, wkb bytes) of a GeoPackage blob."""
    if blob is None or len(blob) < 8 or blob[:2] != b"GP":
        raise ValueError("not a GeoPackage geometry blob")
    flags = blob[3]
    n = _ENVELOPE_DOUBLES.get((flags >> 1) & 0b111)
    if n is None:
        raise ValueError("bad envelope indicator in GeoPackage geometry blob")
    order = "<" if flags & 1 else ">"
    env = struct.unpack_from(f"{order}{n}d", blob, 8) if n else None
    return flags, env, bytes(blob[8 + 8 * n:])


_WKB_START = {k: 8 + 8 * n for k, n in _ENVELOPE_DOUBLES.items()}


def decode(blobs):
    """Decode GeoPackage binary blobs to an array of shapely geometries (None for NULL)."""
    wkbs = []
    for b in blobs:
        if b is None:
            wkbs.append(None)
            continue
        start = _WKB_START.get((b[3] >> 1) & 0b111) if len(b) >= 8 and b[:2] == b"GP" else None
        if start is None:
            _split(b)   # raises the error that says what is wrong with it
        wkbs.append(b[start:])
    return shapely.from_wkb(wkbs)


# ISO WKB of a little-endian POINT Z: byte order 1, type 1001, then x, y, z
_WKB_POINT_Z = np.dtype([("order", "u1"), ("type", "<u4"), ("xyz", "<f8", 3)])


def from_wkb_column(column):
    """Shapely geometries of a pyarrow column of WKB (GDAL's Arrow reader).

    The points layers are nearly all of a store: for a column of nothing but non-empty little-endian
    POINT Zs the coordinates are read straight from Arrow's buffer. shapely.from_wkb would first make a
    Python bytes object of every row, which alone costs as much as GDAL's read. Anything else goes
    through shapely.from_wkb."""
    parts = []
    for chunk in column.chunks:
        offsets = np.frombuffer(chunk.buffers()[1], dtype=np.int32)[chunk.offset:chunk.offset + len(chunk) + 1]
        if chunk.null_count or not len(chunk) or np.any(np.diff(offsets) != _WKB_POINT_Z.itemsize):
            parts.append(shapely.from_wkb(chunk.to_numpy(zero_copy_only=False)))
            continue
        rows = np.frombuffer(chunk.buffers()[2], dtype=_WKB_POINT_Z, count=len(chunk), offset=int(offsets[0]))
        xyz = rows["xyz"]
        if np.any(rows["order"] != 1) or np.any(rows["type"] != 1001) or np.isnan(xyz).any():
            parts.append(shapely.from_wkb(chunk.to_numpy(zero_copy_only=False)))
            continue
        parts.append(shapely.points(xyz))
    return np.concatenate(parts) if parts else np.empty(0, dtype=object)


def _envelope(blob):
    flags, env, wkb = _split(blob)
    if flags & 0b10000:
        return None
    if env is None:
        env_xy = shapely.bounds(shapely.from_wkb(wkb))
        return (env_xy[0], env_xy[2], env_xy[1], env_xy[3])
    return env[:4]


def _st(i):
    def f(blob):
        if blob is None:
            return None
        env = _envelope(blob)
        return None if env is None else env[i]
    return f


def _st_is_empty(blob):
    if blob is None:
        return None
    flags, _, _ = _split(blob)
    return 1 if flags & 0b10000 else 0


def register_functions(conn):
    """Register the SQL functions the GeoPackage R-tree triggers call."""
    for name, i in (("ST_MinX", 0), ("ST_MaxX", 1), ("ST_MinY", 2), ("ST_MaxY", 3)):
        conn.create_function(name, 1, _st(i), deterministic=True)
    conn.create_function("ST_IsEmpty", 1, _st_is_empty, deterministic=True)


_RTREE_TRIGGERS = """
CREATE TRIGGER rtree_{t}_{c}_insert AFTER INSERT ON {t}
WHEN (new.{c} NOT NULL AND NOT ST_IsEmpty(NEW.{c}))
BEGIN
  INSERT OR REPLACE INTO rtree_{t}_{c} VALUES (
    NEW.{i}, ST_MinX(NEW.{c}), ST_MaxX(NEW.{c}), ST_MinY(NEW.{c}), ST_MaxY(NEW.{c}));
END;
CREATE TRIGGER rtree_{t}_{c}_update1 AFTER UPDATE OF {c} ON {t}
WHEN OLD.{i} = NEW.{i} AND (NEW.{c} NOTNULL AND NOT ST_IsEmpty(NEW.{c}))
BEGIN
  INSERT OR REPLACE INTO rtree_{t}_{c} VALUES (
    NEW.{i}, ST_MinX(NEW.{c}), ST_MaxX(NEW.{c}), ST_MinY(NEW.{c}), ST_MaxY(NEW.{c}));
END;
CREATE TRIGGER rtree_{t}_{c}_update2 AFTER UPDATE OF {c} ON {t}
WHEN OLD.{i} = NEW.{i} AND (NEW.{c} ISNULL OR ST_IsEmpty(NEW.{c}))
BEGIN
  DELETE FROM rtree_{t}_{c} WHERE id = OLD.{i};
END;
CREATE TRIGGER rtree_{t}_{c}_update3 AFTER UPDATE ON {t}
WHEN OLD.{i} != NEW.{i} AND (NEW.{c} NOTNULL AND NOT ST_IsEmpty(NEW.{c}))
BEGIN
  DELETE FROM rtree_{t}_{c} WHERE id = OLD.{i};
  INSERT OR REPLACE INTO rtree_{t}_{c} VALUES (
    NEW.{i}, ST_MinX(NEW.{c}), ST_MaxX(NEW.{c}), ST_MinY(NEW.{c}), ST_MaxY(NEW.{c}));
END;
CREATE TRIGGER rtree_{t}_{c}_update4 AFTER UPDATE ON {t}
WHEN OLD.{i} != NEW.{i} AND (NEW.{c} ISNULL OR ST_IsEmpty(NEW.{c}))
BEGIN
  DELETE FROM rtree_{t}_{c} WHERE id IN (OLD.{i}, NEW.{i});
END;
CREATE TRIGGER rtree_{t}_{c}_delete AFTER DELETE ON {t}
WHEN old.{c} NOT NULL
BEGIN
  DELETE FROM rtree_{t}_{c} WHERE id = OLD.{i};
END;
"""


def create_rtree(conn, table, column, id_column="fid"):
    """Add the spec's R-tree index, its triggers and its extension row to a feature table.

    Created when the table is created, before any bulk write, so that every
    feature mapstore writes is indexed by the same triggers GDAL would use.
    """
    names = dict(t=table, c=column, i=id_column)
    conn.execute(ddl("CREATE VIRTUAL TABLE rtree_{t}_{c} USING rtree(id, minx, maxx, miny, maxy)", **names))
    for stmt in ddl(_RTREE_TRIGGERS, **names).split("END;"):
        if stmt.strip():
            conn.execute(stmt + "END;")
    t, c = check_identifier(table), check_identifier(column)
    conn.execute(
        "INSERT INTO gpkg_extensions (table_name, column_name, extension_name, definition, scope)"
        " VALUES (?, ?, 'gpkg_rtree_index', 'http://www.geopackage.org/spec120/#extension_rtree',"
        " 'write-only')",
        (t, c),
    )


def connect(path, readonly=False, timeout=30.0):
    """Open a SQLite connection to a GeoPackage with the ST_* functions registered.

    Autocommit mode: mapstore issues BEGIN IMMEDIATE / COMMIT itself, so a
    stage's writes are exactly one transaction.
    """
    if readonly:
        uri = "file:" + str(path).replace("?", "%3f").replace("#", "%23") + "?mode=ro"
        conn = sqlite3.connect(uri, uri=True, timeout=timeout, isolation_level=None)
    else:
        conn = sqlite3.connect(str(path), timeout=timeout, isolation_level=None)
    register_functions(conn)
    # A stage's transaction can be large; a bigger page cache keeps SQLite from
    # spilling dirty pages (and taking the exclusive lock) before COMMIT, so
    # readers keep reading the previous version while a stage writes.
    conn.execute("PRAGMA cache_size = -262144")
    return conn
