"""The whole job on the bundled sample world, and the CLI's own contract."""

import json
import re

import pytest

from mapstore.cli.main import cli
from mapstore.pipeline import run_demo
from mapstore.store import Store

from conftest import REPO


def test_demo_on_sample_world(tmp_path):
    # the reconstruction of the sample world is measured by bench/reconstruct.py and `make demo`;
    # here the pipeline's plumbing on the real sample data
    out = run_demo(tmp_path / "demo", REPO / "sample_data" / "world", reconstructing=False)
    assert [c for _, c in out["versions"]] == ["init", "ingest", "ingest"]
    with Store.open(out["store"]) as s:
        drives = s.read("drives")
        assert sorted(drives["drive"]) == ["day1", "day2"]
        assert s.count("frames") == int(drives["n_frames"].sum())
    geo = json.loads((tmp_path / "demo" / "frames.geojson").read_text())
    assert len(geo["features"]) == s_count(out)
    assert (tmp_path / "demo" / "world.png").stat().st_size > 10_000
    with pytest.raises(Exception, match="not empty; pass --overwrite"):
        run_demo(tmp_path / "demo", REPO / "sample_data" / "world", reconstructing=False)


def s_count(out):
    return next(l["count"] for l in out["summary"]["layers"] if l["name"] == "frames")


def test_every_command_has_help_and_is_in_the_readme(run_cli):
    readme = (REPO / "README.md").read_text()
    for name, cmd in cli.commands.items():
        r = run_cli(name, "--help")
        assert r.exit_code == 0 and cmd.help, name
        assert re.search(rf"mapstore {re.escape(name)}\b", readme), f"{name} is not documented in the README"
