"""The whole job, stage after stage, on a small world, and the CLI's own contract."""

import json
import re

import pytest
from conftest import REPO

from mapstore.cli.main import cli
from mapstore.errors import BadInput, StoreExists
from mapstore.pipeline import run_demo
from mapstore.store.store import Store


@pytest.mark.slow
def test_whole_pipeline_walks_every_stage_on_a_small_world(demo_run, small_world):
    """run_demo walks STAGES for real: reconstruct, detect, build-map, train localizer, observe, changes, promote
    (the session's run, whose stores after the stages the tests of each stage start from)."""
    outdir, out, kept = demo_run
    assert set(kept) == {"reconstruct", "build_map", "train_localizer", "observe"}
    assert [c for _, c in out["versions"]] == [
        "init", "ingest", "ingest", "reconstruct", "georegister", "detect", "build-map", "train-localizer", "detect",
        "observe", "detect-changes", "promote"]
    assert out["reconstruct"]["frames_registered"] >= 0.9 * out["reconstruct"]["frames_total"]
    ev = out["evaluation"]
    # the small world's figures (docs/measurements.md): every sign of the map, every change of day 2
    assert ev["semantic"]["found"] >= ev["semantic"]["true"] - 1 and ev["semantic"]["false"] <= 1, ev["semantic"]
    assert ev["semantic"]["error_median_m"] < 1.5
    assert ev["changes"]["f1"] >= 0.8, ev["changes"]
    assert ev["realtime_poses"]["day2"]["registered"]["position_error_median_m"] < 2.0
    with Store.open(out["store"]) as s:
        drives = s.read("drives")
        assert sorted(drives["drive"]) == ["day1", "day2"]
        assert s.count("frames") == int(drives["n_frames"].sum())
        assert s.count("semantic_signs") == json.loads((outdir / "semantic_signs.geojson").read_text()
                                                       )["features"].__len__()
    geo = json.loads((outdir / "frames.geojson").read_text())
    assert len(geo["features"]) == s_count(out)
    for png in ("geometric.png", "semantic.png", "changes.png"):
        assert (outdir / png).stat().st_size > 10_000, png
    assert "change detection:" in (outdir / "evaluation.txt").read_text()
    with pytest.raises(StoreExists, match="not empty; pass --overwrite"):
        run_demo(outdir, small_world)


def test_demo_refuses_a_folder_that_is_not_a_world(tmp_path):
    with pytest.raises(BadInput, match="is not a mapstore world .* mapstore synth"):
        run_demo(tmp_path / "demo", REPO / "sample_data")


def s_count(out):
    return next(l["count"] for l in out["summary"]["layers"] if l["name"] == "frames")


def test_every_command_has_help_and_is_in_the_command_reference(run_cli):
    readme = (REPO / "docs" / "cli.md").read_text()
    names = cli.list_commands(None)
    assert len(names) >= 22
    for name in names:
        cmd = cli.get_command(None, name)
        r = run_cli(name, "--help")
        assert r.exit_code == 0 and cmd.help, name
        assert re.search(rf"mapstore {re.escape(name)}\b", readme), f"{name} is not documented in docs/cli.md"


def test_reading_commands_do_not_import_the_models(tmp_path):
    """`mapstore info` and `log` load only their own module: torch and scikit-learn cost seconds a call."""
    import subprocess
    import sys

    store = tmp_path / "m.gpkg"
    code = ("import sys; from mapstore.cli.main import cli\n"
            f"for args in (['init', {str(store)!r}], ['info', {str(store)!r}], ['log', {str(store)!r}]):\n"
            "    try:\n        cli(args, standalone_mode=False)\n    except SystemExit as e:\n        assert not "
            "e.code, e\n"
            "heavy = sorted(m for m in ('torch', 'sklearn', 'matplotlib') if m in sys.modules)\n"
            "print('HEAVY', heavy)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert "HEAVY []" in r.stdout, r.stdout
