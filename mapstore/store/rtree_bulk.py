"""Bulk loading of an empty SQLite R-tree: the packed tree written straight into its shadow tables.

SQLite inserts into an R-tree one row at a time, choosing a leaf and splitting nodes as it goes:
about 17 us a row here, the larger part of writing a million points. GDAL writes its GeoPackages'
R-trees with a bulk loader of its own (C, not callable from Python); this is the same idea in numpy.
The boxes are packed by Sort-Tile-Recursive (Leutenegger, Lopez and Edgington 1997): sorted into
vertical slices by x, each slice by y, cut into evenly filled nodes, level after level up to the root.
The node format is SQLite's own (``rtree.c``): a node is a blob of the tree's node size holding the
depth (root only, big-endian 16 bits), the number of cells (16 bits) and the cells, each a 64-bit
rowid (a feature's id in a leaf, a child node's number above) and the box as 32-bit floats rounded
outwards; ``%_rowid`` maps every id to its leaf and ``%_parent`` every node but the root to its parent.
``rtreecheck`` (SQLite's own checker) passes on the result (tested).
"""

import numpy as np

from mapstore.store import gpkg

RTREE_MAXCELLS = 51   # SQLite's cap on cells a node, whatever the page size
_CELL = np.dtype([("id", ">i8"), ("box", ">f4", 4)])


def is_empty(conn, rtree):
    return conn.execute(gpkg.ddl("SELECT NOT EXISTS (SELECT 1 FROM {r}_rowid)", r=rtree)).fetchone()[0] == 1


_TOWARDS, _AWAY = 1.0 - 1.0 / 8388608.0, 1.0 + 1.0 / 8388608.0


def _outward(lo, hi):
    """float32 boxes that contain the float64 ones, rounded as SQLite rounds them (``rtreeValueDown`` and
    ``rtreeValueUp``: a value that float32 moved inwards is scaled by 1 -/+ 2^-23 and rounded again), so a
    bulk-loaded tree holds the very boxes that inserting the rows would have given it."""
    lo32, hi32 = lo.astype(np.float32), hi.astype(np.float32)
    down = lo32.astype(np.float64) > lo
    lo32[down] = (lo[down] * np.where(lo[down] < 0, _AWAY, _TOWARDS)).astype(np.float32)
    up = hi32.astype(np.float64) < hi
    hi32[up] = (hi[up] * np.where(hi[up] < 0, _TOWARDS, _AWAY)).astype(np.float32)
    return lo32, hi32


def _pack(boxes, m):
    """Sort-Tile-Recursive grouping of ``boxes`` (n, 4: minx, maxx, miny, maxy) into nodes of at most ``m``:
    (order of the boxes, start of each node in that order)."""
    n = len(boxes)
    n_nodes = -(-n // m)
    n_slices = int(np.ceil(np.sqrt(n_nodes)))
    cx = boxes[:, 0].astype(np.float64) + boxes[:, 1]
    cy = boxes[:, 2].astype(np.float64) + boxes[:, 3]
    by_x = np.argsort(cx, kind="stable")
    order, starts, at = [], [], 0
    for sl in np.array_split(by_x, n_slices):
        sl = sl[np.argsort(cy[sl], kind="stable")]
        k = -(-len(sl) // m)
        for part in np.array_split(np.arange(len(sl)), k):   # evenly filled nodes, none nearly empty
            starts.append(at + int(part[0]))
        order.append(sl)
        at += len(sl)
    return np.concatenate(order), np.asarray(starts, dtype=np.int64)


def bulk_load(conn, rtree, ids, minx, maxx, miny, maxy):
    """Fill the empty R-tree ``rtree`` (a 2-D GeoPackage index) with these boxes, in the caller's
    transaction. Raises ValueError if the tree is not empty."""
    rtree = gpkg.check_identifier(rtree)
    if not is_empty(conn, rtree):
        raise ValueError(f"{rtree} is not empty")
    ids = np.asarray(ids, dtype=np.int64)
    if not len(ids):
        return
    node_size = conn.execute(gpkg.ddl("SELECT length(data) FROM {r}_node WHERE nodeno = 1", r=rtree)).fetchone()[0]
    m = min(RTREE_MAXCELLS, (node_size - 4) // _CELL.itemsize)
    x0, x1 = _outward(np.asarray(minx, float), np.asarray(maxx, float))
    y0, y1 = _outward(np.asarray(miny, float), np.asarray(maxy, float))
    boxes = np.column_stack([x0, x1, y0, y1])
    # levels bottom-up: each a list of (cell ids, boxes, node starts); node numbers are given afterwards
    levels = []
    cell_ids = ids
    while True:
        order, starts = _pack(boxes, m) if len(boxes) > m else (np.arange(len(boxes)), np.zeros(1, np.int64))
        cell_ids, boxes = cell_ids[order], boxes[order]
        levels.append([cell_ids, boxes, starts])
        if len(starts) == 1:
            break
        boxes = np.column_stack([np.minimum.reduceat(boxes[:, 0], starts), np.maximum.reduceat(boxes[:, 1], starts),
                                 np.minimum.reduceat(boxes[:, 2], starts), np.maximum.reduceat(boxes[:, 3], starts)])
        cell_ids = np.arange(len(starts))          # the nodes' places in this level; numbers are set below
    # number the nodes: the root 1, then level by level from the top
    next_no = 2
    numbers = []
    for depth, (_, _, starts) in enumerate(reversed(levels)):
        if depth == 0:
            numbers.append(np.array([1], dtype=np.int64))
        else:
            numbers.append(np.arange(next_no, next_no + len(starts), dtype=np.int64))
            next_no += len(starts)
    numbers.reverse()                              # numbers[k]: node numbers of level k (0 = leaves)
    node_rows, parent_rows = [], []
    height = len(levels)
    for k, (cids, bxs, starts) in enumerate(levels):
        if k > 0:
            cids = numbers[k - 1][cids]            # a level's cells point at the nodes below
        cells = np.empty(len(cids), dtype=_CELL)
        cells["id"], cells["box"] = cids, bxs
        ends = np.append(starts[1:], len(cids))
        for no, a, b in zip(numbers[k].tolist(), starts.tolist(), ends.tolist()):
            head = (height - 1 if no == 1 else 0).to_bytes(2, "big") + (b - a).to_bytes(2, "big")
            body = cells[a:b].tobytes()
            node_rows.append((no, head + body + bytes(node_size - 4 - len(body))))
            if k > 0:
                parent_rows.extend((int(c), no) for c in cids[a:b])
        if k == 0:
            leaf_of = np.repeat(numbers[0], np.diff(np.append(starts, len(cids))))
            rowid_rows = zip(cids.tolist(), leaf_of.tolist())
    conn.executemany(gpkg.ddl("INSERT OR REPLACE INTO {r}_node (nodeno, data) VALUES (?, ?)", r=rtree), node_rows)
    conn.executemany(gpkg.ddl("INSERT INTO {r}_rowid (rowid, nodeno) VALUES (?, ?)", r=rtree), rowid_rows)
    conn.executemany(gpkg.ddl("INSERT INTO {r}_parent (nodeno, parentnode) VALUES (?, ?)", r=rtree), parent_rows)
