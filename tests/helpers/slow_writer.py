"""A real writer process for the crash and locking tests.

Usage: slow_writer.py STORE N_ROWS MARKER [SLEEP_S [RELEASE]]
Opens a stage, writes N_ROWS signs in batches, touches MARKER once the first
batch is in the open transaction, then keeps writing (sleeping SLEEP_S between
batches) so the parent can kill it or race it mid-write. With RELEASE, the
transaction stays open until that file exists (at most 120 s).
"""

import sys
import time
from pathlib import Path

from shapely.geometry import Point

from mapstore.store.store import Store

path, n, marker = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3])
pause = float(sys.argv[4]) if len(sys.argv) > 4 else 0.0
release = Path(sys.argv[5]) if len(sys.argv) > 5 else None
store = Store.open(path, write=True)
with store.stage("slow-write", {"n": n}) as w:
    batch = 1000
    for start in range(0, n, batch):
        rows = [dict(sign_class="warning--roadworks--g1", geometry=Point(13.0 + i * 1e-6, 52.0, 1.0))
                for i in range(start, min(n, start + batch))]
        w.add("semantic_signs", rows)
        if start == 0:
            marker.write_text("writing")
        time.sleep(pause)
    deadline = time.time() + 120
    while release is not None and not release.exists() and time.time() < deadline:
        time.sleep(0.05)
store.close()
