"""Bytes the store keeps in BLOB columns: numpy arrays, compressed probability maps, JSON of numpy values.

Arrays are written as .npy bytes and read back without pickle (a store is a
user's file: data, never code).
"""

import io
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


def _jsonable(o):
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    return o


def pack_probs(p):
    """(C, H, W) float probabilities to compressed bytes."""
    return zlib.compress(npy_bytes(np.round(np.clip(p, 0, 1) * 255).astype(np.uint8)), 6)


def unpack_probs(blob):
    """Bytes of :func:`pack_probs` back to (C, H, W) float32 probabilities."""
    return npy_load(zlib.decompress(blob)).astype(np.float32) / 255.0
