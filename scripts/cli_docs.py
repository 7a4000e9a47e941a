"""Rewrite docs/cli.md from the click commands (tests/test_docs.py checks that it is current)."""

from pathlib import Path

from mapstore.cli.docs import render

PAGE = Path(__file__).resolve().parent.parent / "docs" / "cli.md"

if __name__ == "__main__":
    PAGE.write_text(render())
    print(f"wrote {PAGE}")
