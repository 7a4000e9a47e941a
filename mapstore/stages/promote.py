"""Stage ``promote`` (step C.2): pending changes become permanent once enough vehicles on enough days
support them, or are rejected when later drives contradict them.

The evidence is read as sets: one GROUP BY over ``change_evidence`` tallies every pending change's
support and contradiction, distinct vehicles and days; the temporary signs and cautionary areas of the
decided changes are read once and written in one batch a layer (a store with 10^5 pending changes
promotes in seconds: ``bench/promote.py``).
"""

import json
from collections import defaultdict

import pandas as pd

from mapstore.errors import BadInput
from mapstore.stages.detect_changes import PENDING_REMOVAL
from mapstore.taxonomy import SIGN_COLORS

# per pending change: supporting and contradicting drives, distinct supporting vehicles and days
TALLY = """
SELECT c.feature_id,
       count(CASE WHEN e.verdict = 'supports' THEN 1 END),
       count(CASE WHEN e.verdict = 'contradicts' THEN 1 END),
       count(DISTINCT CASE WHEN e.verdict = 'supports' THEN e.vehicle END),
       count(DISTINCT CASE WHEN e.verdict = 'supports' THEN e.day END)
FROM changes_current AS c
LEFT JOIN change_evidence_current AS e ON e.change_feature_id = c.feature_id
WHERE c.status = 'pending'
GROUP BY c.feature_id
"""


def _known(x):
    return x is not None and not pd.isna(x)


def run(store, min_vehicles=2, min_days=2, after_drive=None):
    """Make supported pending changes permanent in the semantic layer; reject contradicted ones. One version.
    ``after_drive``: the drive whose update this promote ends (``mapstore update``), kept in its params."""
    if min_vehicles < 1 or min_days < 1:
        raise BadInput("--min-vehicles and --min-days must be at least 1")
    tally = {int(r[0]): r[1:] for r in store.query(TALLY)}
    ch = store.read("changes", where="status = 'pending'")
    temp = store.read("temporary_signs", where="change_feature_id IS NOT NULL")
    # plain records grouped once: a DataFrame a change (groupby, itertuples) cost a millisecond each
    mine_of = defaultdict(list)
    for t in temp.to_dict("records"):
        mine_of[int(t["change_feature_id"])].append(t)
    edited = store.edited_features("semantic_signs")
    report = dict(min_vehicles=min_vehicles, min_days=min_days, pending=len(ch), promoted=defaultdict(int),
                  rejected=0, waiting=0, kept_edited=[], warnings=[])
    decided = {}                 # change id -> "permanent" | "rejected"
    changes, temp_updates, temp_removed, sem_removed = [], [], [], []
    new_signs, moved_signs = [], []   # (sign, its temporary row)
    for row in ch.to_dict("records"):
        cid = int(row["feature_id"])
        n_sup, n_con, n_veh, n_days = tally.get(cid, (0, 0, 0, 0))
        mine = mine_of.get(cid, [])
        # as many looks against it as for it (its own first sighting included): it was a false alarm
        if n_con >= n_sup:
            changes.append(dict(row, status="rejected"))
            for t in mine:
                if t["status"] == "pending_added":
                    temp_removed.append(int(t["feature_id"]))
                elif t["status"] == PENDING_REMOVAL:
                    temp_updates.append(dict(t, status="confirmed", change_feature_id=None))
            decided[cid] = "rejected"
            report["rejected"] += 1
            continue
        if n_veh < min_vehicles or n_days < min_days:
            report["waiting"] += 1
            continue
        # a sign a person corrected is theirs: a change that would remove or replace it waits for them
        hand = sorted({int(t["semantic_feature_id"]) for t in mine if t["status"] == PENDING_REMOVAL
                       and _known(t["semantic_feature_id"]) and int(t["semantic_feature_id"]) in edited})
        if hand:
            report["waiting"] += 1
            report["kept_edited"] += hand
            report["warnings"].append(
                f"change {cid} ({row['change_type']}) would remove sign {', '.join(map(str, hand))}, which "
                f"was edited by hand in version {edited[hand[0]]}; it stays pending (correct the sign with "
                f"mapstore edit, or delete it)")
            continue
        changes.append(dict(row, status="permanent"))
        moved_keeps = None
        for t in mine:
            if t["status"] == PENDING_REMOVAL:
                old = t["semantic_feature_id"]
                if _known(old):
                    sem_removed.append(int(old))
                    if row["change_type"] == "moved" and int(old) == row["semantic_feature_id"]:
                        moved_keeps = int(old)   # a moved sign keeps its identity
                temp_removed.append(int(t["feature_id"]))
        for t in mine:
            if t["status"] == "pending_added":
                sign = dict(geometry=t["geometry"], sign_class=t["sign_class"],
                            color=SIGN_COLORS.get(t["sign_class"], "unknown"), date_detected=row["first_seen"],
                            confidence=None, evidence_count=int(n_sup), n_points=0, n_images=None,
                            source="promote", method="promoted")
                if moved_keeps is not None:
                    moved_signs.append((dict(sign, feature_id=moved_keeps), t))
                    moved_keeps = None
                else:
                    new_signs.append((sign, t))
        decided[cid] = "permanent"
        report["promoted"][row["change_type"]] += 1
    params = dict(min_vehicles=min_vehicles, min_days=min_days, **({"after_drive": after_drive} if after_drive else {}))
    with store.stage("promote", params) as w:
        if changes:
            w.update("changes", changes)
        if sem_removed:
            w.remove("semantic_signs", sem_removed)
            # what was seen of a sign that is gone, or has moved, is of its old place: a moved sign keeps its
            # identity, and its old observations would pull its refined position back there
            w.remove_where("sign_observations", "semantic_feature_id IN (SELECT value FROM json_each(?))",
                           (json.dumps(sem_removed),))
        if temp_removed:
            w.remove("temporary_signs", temp_removed)
        ids = []
        if moved_signs:
            ids += w.add("semantic_signs", [s for s, _ in moved_signs])
        if new_signs:
            ids += w.add("semantic_signs", [s for s, _ in new_signs])
        temp_updates += [dict(t, status="confirmed", semantic_feature_id=sid, change_feature_id=None)
                         for sid, (_, t) in zip(ids, moved_signs + new_signs)]
        if temp_updates:
            w.update("temporary_signs", temp_updates)
        _areas(w, store, decided)
        report["promoted"] = dict(report["promoted"])
        w.report = report
    return report


def _areas(w, store, decided):
    """The cautionary areas of the decided changes take their change's status (one read, one write)."""
    if not decided:
        return
    a = store.read("cautionary_areas", where="status = 'pending'")
    a = a[a["change_feature_id"].isin(list(decided))]
    if len(a):
        a = a.assign(status=[decided[int(c)] for c in a["change_feature_id"]])
        w.update("cautionary_areas", a)
