import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner
from shapely.geometry import Point

from mapstore.cli.main import cli
from mapstore.evaluation import geometric as eval_geometric
from mapstore.evaluation import signs as eval_signs
from mapstore.store.store import Store

HERE = Path(__file__).parent
REPO = HERE.parent
SHARED = REPO.parent / "shared"
REALDATA = SHARED / "realdata"
VALIDATE_GPKG = Path("/usr/lib/python3/dist-packages/osgeo_utils/samples/validate_gpkg.py")
SYSTEM_PYTHON = "/usr/bin/python3"


def need(condition, what):
    """Skip when a real client is missing on a developer's machine; fail in CI, which installs it."""
    if condition:
        return
    if os.environ.get("CI"):
        pytest.fail(f"{what} is missing in CI: scripts/system-deps.sh should have installed it")
    pytest.skip(f"{what} not installed (run: sudo bash scripts/system-deps.sh)")


def need_realdata():
    need(REALDATA.exists(), f"the shared real data folder {REALDATA}")


@pytest.fixture
def store_path(tmp_path):
    p = tmp_path / "map.gpkg"
    Store.create(p).close()
    return p


@pytest.fixture
def run_cli():
    """Invoke the mapstore CLI in-process; returns the click Result."""
    runner = CliRunner()

    def run(*args, input=None):
        return runner.invoke(cli, [str(a) for a in args], input=input, catch_exceptions=False)

    return run


def mapstore_exe():
    exe = Path(sys.executable).parent / "mapstore"
    return str(exe) if exe.exists() else shutil.which("mapstore")


def run_subprocess(*args, env=None, **kw):
    e = dict(os.environ)
    e.update(env or {})
    return subprocess.run([mapstore_exe(), *map(str, args)], capture_output=True, text=True, env=e, **kw)


def sign(i, cls="regulatory--stop--g1", lon=13.4, lat=52.5):
    return dict(sign_class=cls, confidence=0.5 + i / 1000, evidence_count=i,
                geometry=Point(lon + i * 1e-4, lat + (i % 7) * 1e-4, 40.0 + i % 3))


def assert_signs_found(t, recall, false, error_m):
    """An evaluation of signs against truth (evaluation.signs) reaches these figures."""
    assert t["recall"] >= recall, t
    assert t["false"] <= false, t
    assert t["error_median_m"] < error_m, t


def file_digest(path):
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# One small two-day world, reconstructed once for the whole session: the
# geometric, semantic, real-time and change tests build on it.
@pytest.fixture(scope="session")
def small_world(tmp_path_factory):
    from mapstore.synth.world import synth

    out = tmp_path_factory.mktemp("w640") / "w"
    synth(out, seed=5, length_m=160, days=2, width=640, height=360, fps=10, labels_every=0)
    return out


@pytest.fixture(scope="session")
def reconstructed(small_world, tmp_path_factory):
    from mapstore.stages import ingest, reconstruct

    d = tmp_path_factory.mktemp("rec")
    s = Store.create(d / "m.gpkg")
    ingest.run(s, small_world / "day1" / "video.mp4", "day1", "v1", gps=small_world / "day1" / "track.gpx")
    report = reconstruct.run(s, ["day1"])
    report["truth"] = eval_geometric.cameras(s, small_world)   # evaluation after the stage, outside it
    s.close()
    return d / "m.gpkg", report


def copy_store(path, dst_dir):
    """A store and its frames folder, copied (stages under test must not change a shared store)."""
    dst_dir.mkdir(parents=True, exist_ok=True)
    shutil.copy(path, dst_dir / path.name)
    frames = path.parent / f"{path.stem}_frames"
    if frames.exists():
        shutil.copytree(frames, dst_dir / frames.name)
    return dst_dir / path.name


@pytest.fixture(scope="session")
def mapped(reconstructed, small_world, tmp_path_factory):
    """The small world's store after detect and build-map on day 1 (a copy, shared read-only)."""
    from mapstore.stages import build_map, detect

    path = copy_store(reconstructed[0], tmp_path_factory.mktemp("mapped"))
    with Store.open(path, write=True) as s:
        detect.run(s, "day1")
        report = build_map.run(s)
        report["truth"] = eval_signs.semantic_layer(s, small_world)
    return path, report


@pytest.fixture(scope="session")
def trained_card(mapped, tmp_path_factory):
    """The mapped store with its localizer trained (it learns day 1's reference images alone), and its card."""
    from mapstore.stages import train_localizer

    path = copy_store(mapped[0], tmp_path_factory.mktemp("trained"))
    with Store.open(path, write=True) as s:
        card = train_localizer.run(s, epochs=12)
    return path, card


@pytest.fixture(scope="session")
def trained(trained_card):
    """The trained store: ready for later drives (mapstore update)."""
    return trained_card[0]


@pytest.fixture(scope="session")
def observed(trained_card, small_world, tmp_path_factory):
    """The trained store after day 2 is ingested, detected and observed (one training serves both)."""
    from mapstore.stages import detect, ingest, observe

    path = copy_store(trained_card[0], tmp_path_factory.mktemp("observed"))
    with Store.open(path, write=True) as s:
        ingest.run(s, small_world / "day2" / "video.mp4", "day2", "v2", gps=small_world / "day2" / "track.nmea")
        detect.run(s, "day2")
        products = {}
        report = observe.run(s, "day2", products=products)
        report["truth"] = eval_signs.observed(products, small_world, "day2")
    return path, report, trained_card[1]
