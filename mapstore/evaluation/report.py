"""``mapstore evaluate``: the paper's measures against a synthetic world's truth (evaluation only).

Change detection: the confusion matrix of change types (with "none" for a
missed or a spurious change), accuracy, and precision, recall and F1 per
type. Localization: the semantic layer's signs (as build-map wrote them)
against the first drive's true signs, and each observed drive's signs
against the true signs in its view.
"""

from mapstore.evaluation import changes as changes_mod
from mapstore.evaluation.signs import evaluate_observations, evaluate_signs
from mapstore.evaluation.truth import truth_signs


def evaluate(store, truth):
    out = {"changes": changes_mod.evaluate(store, truth)}
    builds = [v for v in store.versions() if v["command"] == "build-map"]
    if builds:
        v = builds[-1]["id"]
        signs = store.read("semantic_signs", at=v)
        rows = [dict(geometry=g, sign_class=c) for g, c in zip(signs.geometry, signs["sign_class"])]
        drives = sorted(set(store.read("geometric_cameras", at=v)["drive"]))
        out["semantic"] = evaluate_signs(rows, truth_signs(truth, drives))
        out["semantic"]["version"] = v
    obs = store.read("realtime_observations")
    out["realtime"] = {}
    for drive in sorted(set(obs["drive"])):
        o = obs[obs["drive"] == drive]
        r = evaluate_observations([dict(geometry=g, sign_class=c, method=m, expected_error_m=e) for g, c, m, e in
                                   zip(o.geometry, o["sign_class"], o["method"], o["expected_error_m"])], truth, drive)
        if r is not None:
            out["realtime"][drive] = r
    return out


def _pct(x):
    return "-" if x is None else f"{100 * x:.1f} %"


def to_text(r):
    c = r["changes"]
    types = ["added", "removed", "replaced", "moved"]
    cols = types + ["none"]
    lines = [f"change detection: {c['correct']}/{c['true_changes']} true changes found as such, "
             f"{c['found_changes']} reported; accuracy {_pct(c['accuracy'])}, precision {_pct(c['precision'])}, "
             f"recall {_pct(c['recall'])}, F1 {_pct(c['f1'])}",
             "confusion matrix (rows: truth, columns: reported)",
             f"{'':>10}" + "".join(f"{t:>10}" for t in cols)]
    for a in cols:
        lines.append(f"{a:>10}" + "".join(f"{c['confusion'].get(f'{a}->{b}', 0):>10}" for b in cols))
    for t in types:
        p = c["per_type"][t]
        lines.append(f"  {t:<9} precision {_pct(p['precision']):>8}  recall {_pct(p['recall']):>8}  "
                     f"F1 {_pct(p['f1']):>8}  ({p['true']} true, {p['found']} reported)")
    for name, s in [("semantic layer", r.get("semantic"))] + [(f"real-time layer, {d}", s)
                                                              for d, s in r.get("realtime", {}).items()]:
        if not s:
            continue
        line = f"{name}: {s['found']}/{s['true']} signs found, {s['false']} false"
        if "error_median_m" in s:
            line += f", localization error median {s['error_median_m']:.2f} m, std {s['error_std_m']:.2f} m"
        if s.get("error_over_expected"):
            line += "; error over expected, median: " + ", ".join(
                f"{m} {v['median']:.2f} ({v['n']})" for m, v in s["error_over_expected"].items())
        lines.append(line)
    return "\n".join(lines)
