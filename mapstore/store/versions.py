"""What changed between two versions of a store, layer by layer (``Store.diff``, ``mapstore diff``)."""

from dataclasses import dataclass, field

from mapstore.store import gpkg, history


@dataclass
class LayerDiff:
    """What changed in one layer between two versions (rows as dicts)."""

    layer: str
    added: list = field(default_factory=list)
    removed: list = field(default_factory=list)
    modified: list = field(default_factory=list)  # (old, new) pairs

    def __len__(self):
        return len(self.added) + len(self.removed) + len(self.modified)



def diff(store, since, until=None, layers=None):
    """Changes between version ``since`` and ``until`` (current by default), per layer.

    A feature is *added* if it is alive at ``until`` and not at ``since``,
    *removed* in the opposite case, and *modified* if it is alive at both
    with different values. Only rows written after ``since`` are read, so
    the cost follows the number of changes, not the layer's size.
    """
    store._check_version(since)
    if until is not None:
        store._check_version(until)
    until_v = store.head() if until is None else until
    out = {}
    for name in layers or list(store.layers()):
        lay = store.layer(name)
        d = LayerDiff(lay.name)
        if since < until_v:
            # rows alive at `until` written after `since`; rows alive at `since` gone by `until`
            new_where = "v_added > ? AND v_added <= ? AND (v_removed IS NULL OR v_removed > ?)"
            old_where = "v_added <= ? AND v_removed > ? AND v_removed <= ?"
            states = history.all_states(store._conn, lay.name)
            cols, new_rows = store._select(lay, new_where, (since, until_v, until_v), table=states)
            _, old_rows = store._select(lay, old_where, (since, since, until_v), table=states)
            new = {r[0]: row_dict(lay, cols, r) for r in new_rows}
            old = {r[0]: row_dict(lay, cols, r) for r in old_rows}
            for fid in sorted(new.keys() | old.keys()):
                if fid in new and fid in old:
                    if new[fid] != old[fid]:
                        d.modified.append((old[fid], new[fid]))
                elif fid in new:
                    d.added.append(new[fid])
                else:
                    d.removed.append(old[fid])
        out[lay.name] = d
    return out

def row_dict(lay, cols, row):
    d = dict(zip(cols, row[: len(cols)]))
    if lay.geometry:
        blob = row[len(cols)]
        d["geometry"] = None if blob is None else gpkg.decode([blob])[0]
    return d
