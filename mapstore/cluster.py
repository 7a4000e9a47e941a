"""The Dask client that ``--engine dask`` stages run on: a scheduler's address, or a local in-process cluster."""

import logging
from contextlib import contextmanager


@contextmanager
def dask_client(scheduler=None, processes=None):
    """A ``distributed.Client`` for ``scheduler`` (an address), else for a local cluster: of one in-process
    worker with two threads, or with ``processes`` of that many worker processes of one thread each (a
    batch's drives, a task each); closed (and the local cluster shut down) on exit."""
    from distributed import Client, LocalCluster

    # distributed logs every start and stop at INFO; a stage's user wants its own output
    for name in ("distributed", "distributed.scheduler", "distributed.worker", "distributed.core"):
        logging.getLogger(name).setLevel(max(logging.WARNING, logging.getLogger().level))
    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        cluster = LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) \
            if processes is None else \
            LocalCluster(n_workers=processes, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
