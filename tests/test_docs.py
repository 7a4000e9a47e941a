"""The documentation stays true to the code and short where a user reads it."""

import re
import subprocess
import sys
import tomllib
from pathlib import Path

from mapstore.cli.docs import render

REPO = Path(__file__).resolve().parent.parent
DOCS = REPO / "docs"


def _table_cells(text):
    for line in text.splitlines():
        if line.startswith("|") and not re.fullmatch(r"\|[-| :]+\|", line.strip()):
            yield line, [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


def test_cli_page_matches_the_commands():
    """docs/cli.md is generated from the commands: run `python scripts/cli_docs.py` after changing one."""
    assert (DOCS / "cli.md").read_text() == render(), "docs/cli.md is stale: run python scripts/cli_docs.py"


def test_cli_page_lists_every_option_of_every_command():
    from mapstore.cli.main import cli

    page = (DOCS / "cli.md").read_text()
    for name in cli.list_commands(None):
        cmd = cli.get_command(None, name)
        assert f"## mapstore {name}\n" in page, name
        for p in cmd.params:
            for opt in getattr(p, "opts", []):
                if opt.startswith("-"):
                    assert f"`{opt}`" in page, f"{name} {opt}"


def test_the_generated_page_changes_when_a_command_does(monkeypatch):
    """The sync check is not blind: an option added to a command shows in the rendered page."""
    import click

    from mapstore.cli.main import cli

    cmd = cli.get_command(None, "info")
    extra = click.Option(["--an-option-nobody-has"], help="a help text of the test")
    monkeypatch.setattr(cmd, "params", [*cmd.params, extra])
    assert "`--an-option-nobody-has`" in render()
    assert render() != (DOCS / "cli.md").read_text()


def test_readme_is_short_and_in_the_promised_order():
    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    heads = re.findall(r"^## (.+)$", text, re.M)
    assert heads == ["Quick start", "Your own dashcam video", "What comes out", "Read on"], heads
    assert re.search(r"!\[[^\]]+\]\(docs/[^)]+\.png\)", text.split("## Quick start")[0]), "no picture up front"
    for line, cells in _table_cells(text):
        # a command is a command; prose in a README table stays short
        assert all(len(c) <= 100 for c in cells), line


def test_every_link_of_the_readme_and_docs_exists():
    for page in [REPO / "README.md", REPO / "CHANGELOG.md", *DOCS.glob("*.md")]:
        for target in re.findall(r"\]\(([^)#]+)\)", page.read_text()):
            if target.startswith("http"):
                continue
            assert (page.parent / target).exists(), f"{page.name} links to {target}, which does not exist"


def test_measurements_rows_are_short():
    """One row a figure, each cell at most 300 characters: a run history goes to the CHANGELOG."""
    rows = list(_table_cells((DOCS / "measurements.md").read_text()))
    assert len(rows) > 30
    for line, cells in rows:
        assert len(cells) == 3, line
        assert all(len(c) <= 300 for c in cells), line


def test_version_is_one_number_everywhere(tmp_path):
    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    assert re.search(rf"^## \[{re.escape(version)}\] - \d{{4}}-\d\d-\d\d$", (REPO / "CHANGELOG.md").read_text(), re.M)
    r = subprocess.run([sys.executable, "-m", "mapstore.cli.main", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == f"mapstore, version {version}", r.stdout + r.stderr


def test_help_lists_the_commands_in_the_pipelines_order_with_examples(run_cli):
    r = run_cli("--help")
    assert r.exit_code == 0
    listed = [l.split()[0] for l in r.output.split("Commands:")[1].split("Examples:")[0].splitlines() if l.strip()]
    pipeline = ["init", "update", "ingest", "reconstruct", "georegister", "detect", "build-map", "train", "observe",
                "detect-changes", "promote"]
    assert listed[:len(pipeline)] == pipeline, listed
    assert "mapstore update street.gpkg drive1.mp4" in r.output and "mapstore demo out/demo" in r.output
