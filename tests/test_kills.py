"""Every kind of writing stage survives SIGKILL at random points (scripts/killtest.py, on the small world).

CI runs the stages that share the small world's session stores (ingest, build-map, detect-changes, promote,
edit), 10 kills each; ``python scripts/killtest.py`` runs every stage of the pipeline (docs/measurements.md).
"""

import importlib.util
import random
import shutil

import pytest
from conftest import REPO

spec = importlib.util.spec_from_file_location("killtest", REPO / "scripts" / "killtest.py")
killtest = importlib.util.module_from_spec(spec)
spec.loader.exec_module(killtest)
ARGS = dict(killtest.CHAIN)


def _snapshot(store, dst):
    dst.mkdir(parents=True)
    shutil.copy(store, dst / store.name)
    frames = store.parent / f"{store.stem}_frames"
    if frames.exists():
        shutil.copytree(frames, dst / frames.name)
    return dst


def _ten_kills(stage, store, small_world, tmp_path):
    snap = _snapshot(store, tmp_path / "snap")
    args = ARGS[stage]
    if stage == "build-map":
        args = args + ["--force"]            # the mapped store has a map already
    r = killtest.run_stage(stage, args, snap, tmp_path, small_world, 10, random.Random(1))
    assert r["kills"] >= 8 and not r["failures"], r      # a kill may come after the stage has ended
    assert r["survived"] == r["kills"]


def test_ingest_survives_ten_kills(small_world, tmp_path, store_path):
    # an empty store: no demo run needed (tests/conftest.py runs it beside the demo's tests)
    _ten_kills("ingest", store_path, small_world, tmp_path)


@pytest.mark.parametrize("stage,at", [("build-map", "mapped"), ("detect-changes", "observed"), ("edit", "observed")])
def test_stage_survives_ten_kills(stage, at, small_world, mapped, observed, tmp_path):
    _ten_kills(stage, {"mapped": mapped[0], "observed": observed[0]}[at], small_world, tmp_path)


def test_promote_survives_ten_kills(small_world, observed, tmp_path, run_cli):
    snap = _snapshot(observed[0], tmp_path / "snap")
    assert run_cli("detect-changes", killtest.gpkg_in(snap), "--drive", "day2").exit_code == 0
    r = killtest.run_stage("promote", ARGS["promote"], snap, tmp_path, small_world, 10, random.Random(2))
    assert r["kills"] >= 8 and not r["failures"], r
