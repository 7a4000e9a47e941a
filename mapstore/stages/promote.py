"""Stage ``promote`` (step C.2): pending changes become permanent once enough vehicles on enough days
support them, or are rejected when later drives contradict them.
"""

from collections import defaultdict

import pandas as pd

from mapstore.errors import BadInput
from mapstore.stages.detect_changes import PENDING_REMOVAL
from mapstore.taxonomy import SIGN_COLORS


def run(store, min_vehicles=2, min_days=2):
    """Make supported pending changes permanent in the semantic layer; reject contradicted ones. One version."""
    if min_vehicles < 1 or min_days < 1:
        raise BadInput("--min-vehicles and --min-days must be at least 1")
    ch = store.read("changes", where="status = 'pending'")
    ev = store.read("change_evidence")
    temp = store.read("temporary_signs")
    sem = store.read("semantic_signs")
    edited = store.edited_features("semantic_signs")
    report = dict(min_vehicles=min_vehicles, min_days=min_days, pending=len(ch), promoted=defaultdict(int),
                  rejected=0, waiting=0, kept_edited=[], warnings=[])
    with store.stage("promote", dict(min_vehicles=min_vehicles, min_days=min_days)) as w:
        for r in ch.itertuples():
            e = ev[ev["change_feature_id"] == r.feature_id]
            sup, con = e[e["verdict"] == "supports"], e[e["verdict"] == "contradicts"]
            mine = temp[temp["change_feature_id"] == r.feature_id]
            row = {k: v for k, v in r._asdict().items() if k != "Index"}
            # as many looks against it as for it (its own first sighting included): it was a false alarm
            if len(con) >= len(sup):
                row["status"] = "rejected"
                w.update("changes", [row])
                for t in mine.itertuples():
                    if t.status == "pending_added":
                        w.remove("temporary_signs", [t.feature_id])
                    elif t.status == PENDING_REMOVAL:
                        w.update("temporary_signs", [_temp(t, status="confirmed", change_feature_id=None)])
                _area(w, store, r.feature_id, "rejected")
                report["rejected"] += 1
                continue
            if sup["vehicle"].nunique() < min_vehicles or sup["day"].nunique() < min_days:
                report["waiting"] += 1
                continue
            # a sign a person corrected is theirs: a change that would remove or replace it waits for them
            hand = sorted({int(t.semantic_feature_id) for t in mine.itertuples() if t.status == PENDING_REMOVAL
                           and not pd.isna(t.semantic_feature_id) and int(t.semantic_feature_id) in edited})
            if hand:
                report["waiting"] += 1
                report["kept_edited"] += hand
                report["warnings"].append(
                    f"change {r.feature_id} ({r.change_type}) would remove sign {', '.join(map(str, hand))}, which "
                    f"was edited by hand in version {edited[hand[0]]}; it stays pending (correct the sign with "
                    f"mapstore edit, or delete it)")
                continue
            row["status"] = "permanent"
            w.update("changes", [row])
            for t in mine.itertuples():
                if t.status == PENDING_REMOVAL:
                    if t.semantic_feature_id is not None and not pd.isna(t.semantic_feature_id):
                        w.remove("semantic_signs", [int(t.semantic_feature_id)])
                    w.remove("temporary_signs", [t.feature_id])
            for t in mine.itertuples():
                if t.status == "pending_added":
                    old_sem = sem[sem["feature_id"] == r.semantic_feature_id] if r.change_type == "moved" else sem[:0]
                    sign = dict(geometry=t.geometry, sign_class=t.sign_class, color=_color(t.sign_class),
                                date_detected=r.first_seen, confidence=None, evidence_count=len(sup), n_points=0,
                                n_images=None, source="promote", method="promoted")
                    if len(old_sem):  # a moved sign keeps its identity
                        sid = w.add("semantic_signs", [sign], feature_ids=[int(r.semantic_feature_id)])[0]
                    else:
                        sid = w.add("semantic_signs", [sign])[0]
                    w.update("temporary_signs", [_temp(t, status="confirmed", semantic_feature_id=sid,
                                                       change_feature_id=None)])
            _area(w, store, r.feature_id, "permanent")
            report["promoted"][r.change_type] += 1
        report["promoted"] = dict(report["promoted"])
        w.report = report
    return report


def _temp(t, **kw):
    d = {k: v for k, v in t._asdict().items() if k != "Index"}
    d.update(kw)
    return d


def _area(w, store, change_id, status):
    a = store.read("cautionary_areas", where="change_feature_id = ?", args=(int(change_id),))
    if len(a):
        rows = [{k: v for k, v in r._asdict().items() if k != "Index"} for r in a.itertuples()]
        for r in rows:
            r["status"] = status
        w.update("cautionary_areas", rows)


def _color(cls):
    return SIGN_COLORS.get(cls, "unknown")
