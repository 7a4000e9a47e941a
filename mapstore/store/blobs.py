"""Bytes the store keeps in BLOB columns: numpy arrays, compressed probability maps, JSON of numpy values.

Arrays are written as .npy bytes and read back without pickle (a store is a
user's file: data, never code).
"""

import io
import json
import zlib

import numpy as np


def npy_bytes(arr):
    """An array as .npy bytes (no pickle)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def npy_load(blob):
    """Read .npy bytes written by :func:`npy_bytes`; refuses pickled objects."""
    return np.load(io.BytesIO(blob), allow_pickle=False)


def json_default(o):
    """``json.dumps(default=...)`` for the numpy values reports carry: numbers, NaN as null, arrays as lists."""
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return None if np.isnan(o) else float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def jsonable(o):
    """``o`` (dicts, lists, numpy values) as plain JSON values."""
    return json.loads(json.dumps(o, default=json_default))


def pack_probs(p):
    """(C, H, W) float probabilities to compressed bytes."""
    return zlib.compress(npy_bytes(np.round(np.clip(p, 0, 1) * 255).astype(np.uint8)), 6)


def unpack_probs(blob):
    """Bytes of :func:`pack_probs` back to (C, H, W) float32 probabilities."""
    return npy_load(zlib.decompress(blob)).astype(np.float32) / 255.0
