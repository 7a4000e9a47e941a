"""Property: for random sequences of stage writes, reading --at v is the state after v,
and diff --since v is the difference between that state and now."""

import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shapely.geometry import Point

from mapstore.store.store import Store

CLASSES = ["regulatory--stop--g1", "regulatory--yield--g1", "warning--roadworks--g1"]

op = st.one_of(
    st.tuples(st.just("add"), st.integers(1, 4), st.sampled_from(CLASSES)),
    st.tuples(st.just("remove"), st.integers(0, 50)),
    st.tuples(st.just("update"), st.integers(0, 50), st.sampled_from(CLASSES), st.floats(-1, 1)),
    st.tuples(st.just("noop"),),
)
stage = st.lists(op, min_size=0, max_size=4)


def _state(df):
    return {int(r.feature_id): (r.sign_class, round(r.geometry.x, 9), round(r.geometry.y, 9))
            for r in df.itertuples()}


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(stage, min_size=1, max_size=6))
def test_read_at_and_diff_since_match_a_model(stages):
    with tempfile.TemporaryDirectory() as d:
        s = Store.create(Path(d) / "p.gpkg")
        model = {}
        states, exact = [dict(model)], [dict(model)]
        next_id = 1
        for ops in stages:
            with s.stage("prop") as w:
                for o in ops:
                    alive = sorted(model)
                    if o[0] == "add":
                        rows = [dict(sign_class=o[2], geometry=Point(10 + next_id * 1e-3 + k * 1e-4, 50.0, 1.0))
                                for k in range(o[1])]
                        ids = w.add("semantic_signs", rows)
                        for k, fid in enumerate(ids):
                            model[fid] = (o[2], rows[k]["geometry"].x, 50.0)
                        next_id = max(ids) + 1
                    elif o[0] == "remove" and alive:
                        fid = alive[o[1] % len(alive)]
                        w.remove("semantic_signs", [fid])
                        del model[fid]
                    elif o[0] == "update" and alive:
                        fid = alive[o[1] % len(alive)]
                        _, x, y = model[fid]
                        x = x + o[3] * 1e-4   # exact: the store keeps what was written, to the last bit
                        w.update("semantic_signs", [dict(feature_id=fid, sign_class=o[2], geometry=Point(x, y, 1.0))])
                        model[fid] = (o[2], x, y)
            states.append({f: (c, round(x, 9), round(y, 9)) for f, (c, x, y) in model.items()})
            exact.append(dict(model))
        head = s.head()
        assert head == len(stages)
        for v, expect in enumerate(states):
            assert _state(s.read("semantic_signs", at=v)) == expect
        now = states[-1]
        for v, then in enumerate(states):
            d = s.diff(v)["semantic_signs"]
            assert {r["feature_id"] for r in d.added} == set(now) - set(then)
            assert {r["feature_id"] for r in d.removed} == set(then) - set(now)
            e_now, e_then = exact[-1], exact[v]   # a rewrite that changes nothing is no modification
            assert {o["feature_id"] for o, n in d.modified} == {f for f in set(now) & set(then)
                                                                if e_now[f] != e_then[f]}
        s.close()
