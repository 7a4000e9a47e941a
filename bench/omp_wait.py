"""Two torch processes side by side on this machine's cores, OpenMP spinning or waiting passively.

    python bench/omp_wait.py [--steps 15]

Why: `make test` runs the suite on two pytest-xdist processes, and torch's OpenMP threads spin while they
wait; two processes each spinning their threads on two cores take the cores from each other.
``tests/conftest.py`` sets ``OMP_WAIT_POLICY=PASSIVE`` in the xdist workers on this measurement.
Prints each setting's time and its ratio to one process alone with OpenMP's default.
"""

import argparse
import os
import subprocess
import sys
import time

LOOP = """
import torch
from mapstore.perception.nets import SegNet
torch.manual_seed(0)
net = SegNet()
opt = torch.optim.AdamW(net.parameters(), 1e-3)
x, y = torch.randn(4, 3, 180, 320), torch.randint(0, 8, (4, 90, 160))
for _ in range({steps}):
    loss = torch.nn.functional.cross_entropy(net(x), y)
    opt.zero_grad()
    loss.backward()
    opt.step()
"""


def side_by_side(copies, steps, env):
    """Wall time of ``copies`` processes running the training loop at once (the slowest one's)."""
    e = dict(os.environ, **env)
    t = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, "-c", LOOP.format(steps=steps)], env=e) for _ in range(copies)]
    if any(p.wait() for p in procs):
        sys.exit("a training loop failed")
    return time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=15, help="training steps per process")
    a = ap.parse_args()
    runs = [("one process, OpenMP default", 1, {}),
            ("one process, passive", 1, {"OMP_WAIT_POLICY": "PASSIVE"}),
            ("two side by side, OpenMP default", 2, {}),
            ("two side by side, passive", 2, {"OMP_WAIT_POLICY": "PASSIVE"})]
    base = None
    print(f"{os.cpu_count()} cores, {a.steps} SegNet training steps per process (a batch of 4 at 320x180)")
    for name, copies, env in runs:
        s = side_by_side(copies, a.steps, env)
        base = base or s
        print(f"{name:<34} {s:6.1f} s  {s / base:5.2f}x")


if __name__ == "__main__":
    main()
