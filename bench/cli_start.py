"""How long a reading command takes to start: `mapstore info` as shipped (each command's module imported
only when it runs) beside the same call with every command's module imported first (the old start).

    python bench/cli_start.py [--runs 5]

Each run is a fresh Python process; the fastest of ``--runs`` counts. Prints seconds for both and
their ratio, then ``result: lazy_s=... eager_s=... speedup=...``.
"""

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CALL = ("import sys; from mapstore.cli.main import cli\n"
        "{warm}"
        "try:\n    cli(['info', sys.argv[1]], standalone_mode=False)\nexcept SystemExit as e:\n    sys.exit(e.code)\n")
EAGER = "[cli.get_command(None, n) for n in cli.list_commands(None)]\n"


def fastest(code, store, runs):
    best = float("inf")
    for _ in range(runs):
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", code, str(store)], check=True, capture_output=True)
        best = min(best, time.perf_counter() - t)
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        store = Path(d) / "m.gpkg"
        subprocess.run([sys.executable, "-c", "from mapstore.store.store import Store; import sys; "
                        "Store.create(sys.argv[1]).close()", str(store)], check=True)
        lazy = fastest(CALL.format(warm=""), store, a.runs)
        eager = fastest(CALL.format(warm=EAGER), store, a.runs)
    print(f"mapstore info, fastest of {a.runs} fresh processes: {lazy:.2f} s; with every command imported "
          f"first: {eager:.2f} s ({eager / lazy:.1f}x)")
    print(f"result: lazy_s={lazy:.3f} eager_s={eager:.3f} speedup={eager / lazy:.2f}")


if __name__ == "__main__":
    main()
