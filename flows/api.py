"""One Prefect API per run.

A run reports to the API in ``PREFECT_API_URL`` when one is set (a real server where
staff work, backed by PostgreSQL). Otherwise the command starts one local server (SQLite
in ``PREFECT_HOME``) for the whole run, points this process at it, and stops it at
the end. Worker processes never talk to Prefect (``flows.executors``), so none ever
starts a server of its own.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

SERVICES_OFF_FOR_A_RUN = ("TRIGGERS", "EVENT_PERSISTER")


@dataclass(frozen=True)
class RunApi:
    url: str
    started_here: bool
    start_seconds: float


_PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>


def _die_with_parent(parent_pid: int) -> Callable[[], None]:
    """A ``preexec_fn``: the child gets SIGTERM when the thread that started it ends.

    So a run killed outright (SIGKILL, the OOM killer) cannot leave its server behind;
    the kernel signals it. libc is loaded here, before the fork.
    """
    libc = ctypes.CDLL(None, use_errno=True)

    def preexec() -> None:
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        # The parent may have died between the fork and the prctl: then no signal comes.
        if os.getppid() != parent_pid:
            os._exit(1)

    return preexec


class _SubprocessDyingWithParent:
    """The ``subprocess`` module as Prefect's server module sees it while it starts
    the server: the same, except that ``Popen`` children die with this process."""

    def __init__(self, preexec: Callable[[], None]) -> None:
        self._preexec = preexec

    def __getattr__(self, name: str) -> Any:
        return getattr(subprocess, name)

    def Popen(self, *args: Any, **kwargs: Any) -> subprocess.Popen:
        kwargs.setdefault("preexec_fn", self._preexec)
        return subprocess.Popen(*args, **kwargs)


def _start_server(server: Any, timeout: int) -> None:
    """Start Prefect's server subprocess so that it dies with this process (Linux).

    Prefect starts it with a plain ``subprocess.Popen``; its module's reference to
    ``subprocess`` is swapped for the start only, so nothing else is affected. Must be
    called from a thread that lives as long as the run (the death signal follows the
    thread that forked): run_api is entered from the command's main thread.
    """
    if not sys.platform.startswith("linux"):
        server.start(timeout=timeout)
        return
    import prefect.server.api.server as server_module

    real = server_module.subprocess
    server_module.subprocess = _SubprocessDyingWithParent(_die_with_parent(os.getpid()))
    try:
        server.start(timeout=timeout)
    finally:
        server_module.subprocess = real


@contextmanager
def run_api(startup_timeout_s: int = 120) -> Iterator[RunApi]:
    """The run's Prefect API: the configured one, or a local server started for it."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    configured = PREFECT_API_URL.value()
    if configured:
        yield RunApi(configured, False, 0.0)
        return
    from prefect.server.api.server import SubprocessASGIServer

    # The server process takes its settings from this environment when it starts.
    # An archive machine is often offline: the server started here never phones home.
    # It lives for one run and nobody can set automations on it: the services that
    # evaluate automations and keep the event feed would only take CPU from the
    # workers. Flow and task runs, their states and logs are recorded as ever.
    server_env = {"PREFECT_SERVER_ANALYTICS_ENABLED": "false",
                  **{f"PREFECT_SERVER_SERVICES_{name}_ENABLED": "false" for name in SERVICES_OFF_FOR_A_RUN}}
    saved = {k: os.environ.get(k) for k in server_env}
    os.environ.update({k: os.environ.get(k) or v for k, v in server_env.items()})
    started = time.perf_counter()
    server = SubprocessASGIServer()
    try:
        _start_server(server, startup_timeout_s)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    info = RunApi(server.api_url, True, time.perf_counter() - started)
    previous = os.environ.get("PREFECT_API_URL")
    # The environment too, so that child processes (workers) learn the same URL.
    os.environ["PREFECT_API_URL"] = server.api_url
    try:
        with temporary_settings(updates={PREFECT_API_URL: server.api_url}):
            yield info
    finally:
        if previous is None:
            os.environ.pop("PREFECT_API_URL", None)
        else:
            os.environ["PREFECT_API_URL"] = previous
        # Logs and events still queued for the API are sent before it goes away.
        from prefect.events.worker import EventsWorker
        from prefect.logging.handlers import APILogWorker

        APILogWorker.drain_all(timeout=5)
        EventsWorker.drain_all(timeout=5)
        server.stop()
