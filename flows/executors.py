"""Where the units of work run: this process, a local Dask cluster, or an existing one.

Every executor offers ``submit(fn, *args) -> concurrent.futures.Future`` and a number
of ``slots`` (how many units run at once). Units are plain functions of small dicts
(``flows.work``), so they run the same anywhere; the archive root must be on a
filesystem every worker sees. Nothing here imports Prefect: workers never talk to a
Prefect API, so none ever starts a server of its own. The run's one API is the one
the flow reports to (``flows.api``).
"""

from __future__ import annotations

import concurrent.futures
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

# A local cluster's own housekeeping, made rarer: by default each worker samples its
# stacks every 10 ms for Dask's profiler, every nanny reads its worker's memory every
# 100 ms and every process ticks its event loop every 20 ms. Idle, two workers then
# burn about a tenth of a core; on a machine of few cores that is taken from the
# captures. Memory is still watched (the nanny's limit holds), once a second.
LOCAL_CLUSTER_CONFIG: dict[str, Any] = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "200ms",
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.worker.memory.monitor-interval": "1s",
}


@dataclass
class Executor:
    """A pool of worker slots that runs plain functions and returns futures."""

    kind: str  # "in-process", "local-dask" or "dask"
    slots: int
    submit_fn: Callable[..., concurrent.futures.Future]
    description: str

    def submit(self, fn: Callable[..., Any], *args: Any) -> concurrent.futures.Future:
        return self.submit_fn(fn, *args)


def _dask_executor(client, kind: str, description: str) -> Executor:
    workers = client.scheduler_info(n_workers=-1)["workers"]
    slots = sum(w.get("nthreads", 1) for w in workers.values()) or 1
    # pure=False: each submission is its own unit, even with equal arguments.
    executor = client.get_executor(pure=False)
    return Executor(kind, slots, executor.submit, description)


@contextmanager
def open_executor(workers: int = 0, address: str | None = None) -> Iterator[Executor]:
    """The executor of one run, started once and shut down after it.

    ``address`` (``tcp://HOST:PORT``): an existing ``dask.distributed`` scheduler, left
    running afterwards. ``workers`` > 0: a local Dask cluster of that many worker
    processes, one thread each (the stages are CPU-bound Python and numpy; threads
    only contend for the interpreter lock). Otherwise one unit at a time in this
    process.
    """
    if address:
        from distributed import Client

        with Client(address, timeout="30s") as client:
            yield _dask_executor(client, "dask", f"Dask scheduler {address}")
        return
    if workers > 0:
        import dask
        from distributed import Client, LocalCluster

        # Worker processes inherit this environment: PREFECT_API_URL among it, so a
        # worker that ever reported to Prefect would report to the run's one API.
        env = {k: os.environ[k] for k in ("PREFECT_API_URL",) if os.environ.get(k)}
        with dask.config.set(LOCAL_CLUSTER_CONFIG), \
                LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                             env=env) as cluster, \
                Client(cluster) as client:
            client.wait_for_workers(workers, timeout=120)
            yield _dask_executor(client, "local-dask", f"local Dask cluster of {workers} worker processes")
        return
    with concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="capture") as pool:
        yield Executor("in-process", 1, pool.submit, "this process, one capture at a time")
