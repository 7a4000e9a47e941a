import os

# Two pytest-xdist processes on two cores: OpenMP's threads (torch's) spin while they wait, and each
# process's spinning takes the cores the other needs: two training loops side by side took 15.3 s
# spinning, 8.3 s waiting passively (python bench/omp_wait.py). Set before torch is imported.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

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


# `make test` runs the suite on two processes (pytest-xdist, -n 2 --dist loadgroup). A session or module
# fixture is made once per process, so every test that reads the demo run's stores goes to one process (the
# demo is minutes), and the rest go file by file (a file's module fixtures are made once).
DEMO_FIXTURES = {"demo_run", "reconstructed", "mapped", "trained_card", "trained", "observed"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        group = "demo" if DEMO_FIXTURES & set(getattr(item, "fixturenames", ())) else item.path.name
        item.add_marker(pytest.mark.xdist_group(group))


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


# One small two-day world for the whole session: the demo runs on it once (demo_run), and the
# geometric, semantic, real-time and change tests build on it.
@pytest.fixture(scope="session")
def small_world(tmp_path_factory):
    from mapstore.synth.world import synth

    out = tmp_path_factory.mktemp("w640") / "w"
    synth(out, seed=5, length_m=160, days=2, width=640, height=360, fps=10, labels_every=0)
    return out


# A smaller one (100 m, 320x180) for ingest's tests, which need a video and its truth, not a map.
@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory):
    from mapstore.synth.world import synth

    out = tmp_path_factory.mktemp("world") / "w"
    synth(out, seed=3, length_m=100, days=2, width=320, height=180, fps=10)
    return out


def copy_store(path, dst_dir):
    """A store and its frames folder, copied (stages under test must not change a shared store)."""
    dst_dir.mkdir(parents=True, exist_ok=True)
    shutil.copy(path, dst_dir / path.name)
    frames = path.parent / f"{path.stem}_frames"
    if frames.exists():
        shutil.copytree(frames, dst_dir / frames.name)
    return dst_dir / path.name


@pytest.fixture(scope="session")
def demo_run(small_world, tmp_path_factory):
    """The demo on the small world, once for the session: test_pipeline reads what it made, and the tests of
    each stage start from copies of its store as reconstruct, build-map, train-localizer and observe left it.
    Returns (outdir, run_demo's result, {stage key: store copy})."""
    from mapstore.pipeline import run_demo

    outdir = tmp_path_factory.mktemp("demo") / "demo"
    after = tmp_path_factory.mktemp("after")
    kept = {}

    def keep(key, report):
        if key in ("reconstruct", "build_map", "train_localizer", "observe"):
            kept[key] = copy_store(outdir / "map.gpkg", after / key)

    # SIFT at octave 0: the default for these 640x360 frames (-1, the frame upsampled) is about 3x the
    # reconstruction's time; the wide-lens calibration test and the GoPro test (848x480) run it
    out = run_demo(outdir, small_world, localizer_epochs=12, on_stage=keep, first_octave=0)
    return outdir, out, kept


@pytest.fixture(scope="session")
def reconstructed(demo_run, small_world):
    """The small world's store after reconstruct (both days ingested, day 1 reconstructed), and its report."""
    _, out, kept = demo_run
    with Store.open(kept["reconstruct"]) as s:
        truth = eval_geometric.cameras(s, small_world)   # evaluation after the stage, outside it
    return kept["reconstruct"], dict(out["reconstruct"], truth=truth)


@pytest.fixture(scope="session")
def mapped(demo_run, small_world):
    """The store after georegister with day 2, detect and build-map on day 1 (shared read-only)."""
    _, out, kept = demo_run
    with Store.open(kept["build_map"]) as s:
        truth = eval_signs.semantic_layer(s, small_world)
    return kept["build_map"], dict(out["build_map"], truth=truth)


@pytest.fixture(scope="session")
def trained_card(demo_run):
    """The mapped store with its localizer trained, and its card."""
    _, out, kept = demo_run
    return kept["train_localizer"], out["train_localizer"]


@pytest.fixture(scope="session")
def trained(trained_card):
    """The trained store: ready for later drives (mapstore update)."""
    return trained_card[0]


@pytest.fixture(scope="session")
def observed(demo_run):
    """The trained store after day 2 is detected and observed, before detect-changes."""
    _, out, kept = demo_run
    return kept["observe"], dict(out["observe"], truth=out["observe_truth"]), out["train_localizer"]
