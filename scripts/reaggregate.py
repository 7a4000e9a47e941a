"""Each map sign's position averaged again from what a fleet store kept of it, with the localizer's
observations given other expected errors: how much the weights alone move the semantic layer's error.

    python scripts/reaggregate.py OUT/map.gpkg W [--factor 1.0 1.9] [--day N]

For every sign of ``semantic_signs`` with rows in ``sign_observations``: the robust weighted mean of
`detect-changes` (``robust_mean``) over those rows, the expected error of each localizer observation
multiplied by the factor (relative to what the store holds), and the median horizontal error against the
world's true signs of day N (the last day by default). Factor 1 gives the store's own positions back.
The store is only read; the truth only after.
"""

import argparse
from pathlib import Path

import geopandas as gpd
import numpy as np

from mapstore.geo import LocalFrame
from mapstore.geometry.aggregate import robust_mean
from mapstore.store.store import Store


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("store", type=Path)
    ap.add_argument("world", type=Path)
    ap.add_argument("--factor", type=float, nargs="+", default=[1.0, 1.9])
    ap.add_argument("--day", type=int)
    a = ap.parse_args()
    with Store.open(a.store) as s:
        rows, obs, signs = s.read("sign_observations"), s.read("realtime_observations"), s.read("semantic_signs")
    method = dict(zip(obs["feature_id"], obs["method"]))
    days = sorted(a.world.glob("truth/signs_day*.geojson"), key=lambda p: int(p.stem.split("day")[1]))
    truth = gpd.read_file(a.world / "truth" / f"signs_day{a.day}.geojson" if a.day else days[-1])
    f = LocalFrame(float(truth.geometry.x.mean()), float(truth.geometry.y.mean()), 0.0)
    T = np.column_stack(f.to_local(truth.geometry.x.values, truth.geometry.y.values, np.zeros(len(truth))))

    def error(xy, cls):
        same = T[(truth["sign_class"] == cls).to_numpy(), :2]
        return float(np.linalg.norm(same - xy[:2], axis=1).min()) if len(same) else np.nan

    for factor in a.factor:
        errs = []
        for _, sign in signs.iterrows():
            mine = rows[rows["semantic_feature_id"] == sign["feature_id"]]
            if not len(mine):
                continue
            xyz = np.column_stack(f.to_local(mine["lon"].values, mine["lat"].values, mine["h"].values))
            local = [o is not None and not np.isnan(o) and method.get(int(o)) == "localizer"
                     for o in mine["observation_id"]]
            sigma = mine["expected_error_m"].to_numpy() * np.where(local, factor, 1.0)
            errs.append(error(robust_mean(xyz, sigma)[0], sign["sign_class"]))
        print(f"localizer factor {factor:g}: {len(errs)} signs, median error {np.nanmedian(errs):.3f} m")


if __name__ == "__main__":
    main()
