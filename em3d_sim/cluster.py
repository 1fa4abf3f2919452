"""The Dask cluster of the engines that fan work out: ``em3d dataset generate`` and ``em3d bench``.

One place for how a command gets its workers: a LocalCluster of ``workers`` processes (one task
thread each, its logs silenced below ERROR) started and closed here, or an existing cluster joined at
its scheduler's address (``tcp://HOST:PORT``) and left running. Tasks and their results travel by
pickle; files do not: the workers of a joined cluster must see the folders a command names (its
output, its cache) at the same paths as the client.

Dask (``pip install 'em3d[dist]'``) is imported only when a cluster is asked for.
"""
from __future__ import annotations

import contextlib
import logging
import os
from types import ModuleType
from typing import Any, Callable, Iterator

from em3d_core.errors import InputError

#: how long a client tries to reach a scheduler given by address (seconds)
CONNECT_TIMEOUT_S = 30.0


def require_distributed(command: str) -> ModuleType:
    """``distributed``, or an InputError saying that ``command`` needs Dask and how to install it."""
    try:
        import distributed
    except ImportError:
        raise InputError(f"'{command}' needs Dask; install it with: pip install 'em3d[dist]'") from None
    return distributed


def check_cluster_options(workers: int | None, scheduler: str | None, *, command: str) -> None:
    """Refuse ``--workers`` below 1, ``--workers`` with ``--scheduler``, and a malformed scheduler address.

    Raises
    ------
    InputError : naming the option at fault (``--workers`` or ``--scheduler``).
    """
    if workers is not None and workers < 1:
        raise InputError(f"must be >= 1, got {workers}", field="--workers")
    if workers is not None and scheduler is not None:
        raise InputError("give either --workers or --scheduler, not both", field="--scheduler")
    if scheduler is not None:
        check_scheduler_address(scheduler, command=command)


def check_scheduler_address(address: str, *, command: str) -> str:
    """``address`` if it is a Dask scheduler address (``tcp://HOST:PORT``; ``tls://``, ``ws://``... too).

    Only its form is checked (known scheme, a host, a port in 1..65535); :func:`dask_client` finds
    out whether a scheduler answers there.

    Raises
    ------
    InputError : field ``--scheduler``, saying what is wrong with the address.
    """
    require_distributed(command)
    from distributed.comm.addressing import parse_address, parse_host_port
    from distributed.comm.registry import get_backend

    try:
        scheme, loc = parse_address(address, strict=False)
        get_backend(scheme)                      # a scheme Dask knows
        if scheme != "inproc":
            host, port = parse_host_port(loc)
            if not host:
                raise ValueError("no host")
            if not 0 < int(port) < 65536:
                raise ValueError(f"port {port} outside 1..65535")
    except (ValueError, TypeError) as exc:
        raise InputError(f"{address!r} is not a Dask scheduler address ({exc}); give tcp://HOST:PORT",
                         field="--scheduler") from None
    return address


@contextlib.contextmanager
def dask_client(*, workers: int | None, scheduler: str | None, command: str,
                connect_timeout_s: float | None = None,
                initializer: Callable[..., Any] | None = None, initargs: tuple = ()) -> Iterator[Any]:
    """A ``distributed.Client`` on a LocalCluster of ``workers`` processes, or on the cluster at ``scheduler``.

    Parameters
    ----------
    workers : worker processes of the LocalCluster started here (default: the CPU count), one task
        thread each; they leave SIGINT to the client (:func:`_ignore_sigint`). The cluster is closed
        on leaving.
    scheduler : address of an existing scheduler to join instead (left running on leaving).
    command : the command asking (named in the error when Dask is not installed).
    connect_timeout_s : how long to try reaching ``scheduler`` (default :data:`CONNECT_TIMEOUT_S`).
    initializer, initargs : ``initializer(*initargs)`` runs once in every worker process before its
        first task, also in workers that join or restart later (a worker plugin), like the
        initializer of a ``ProcessPoolExecutor``.

    Raises
    ------
    InputError : Dask is missing, or no scheduler answers at ``scheduler`` (field ``--scheduler``).
    """
    distributed = require_distributed(command)
    cluster = None
    if scheduler is None:
        cluster = distributed.LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                                           processes=True, dashboard_address=None, silence_logs=logging.ERROR,
                                           death_timeout=30)
    try:
        if cluster is not None:
            client = distributed.Client(cluster)
        else:
            timeout = CONNECT_TIMEOUT_S if connect_timeout_s is None else connect_timeout_s
            try:
                client = distributed.Client(scheduler, timeout=timeout)
            except (OSError, TimeoutError) as exc:
                raise InputError(f"cannot reach the Dask scheduler ({exc})", field="--scheduler") from None
        try:
            if cluster is not None:    # our own children: a Ctrl-C is the client's to handle
                client.register_plugin(_initializer_plugin(_ignore_sigint, ()), name="em3d-ignore-sigint")
            if initializer is not None:
                client.register_plugin(_initializer_plugin(initializer, initargs),
                                       name=f"em3d-init-{getattr(initializer, '__qualname__', 'fn')}")
            yield client
        finally:
            with contextlib.suppress(Exception):
                client.close()
    finally:
        if cluster is not None:
            with contextlib.suppress(Exception):
                cluster.close()


def worker_count(client: Any) -> int:
    """How many workers the scheduler of ``client`` has now."""
    return len(client.scheduler_info().get("workers", {}))


def _ignore_sigint() -> None:
    """In a LocalCluster's worker: ignore SIGINT. A Ctrl-C in a terminal reaches the whole process
    group; the client alone stops the work (cancels the tasks, closes the cluster, says
    "interrupted"), instead of each worker printing its own KeyboardInterrupt traceback."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _initializer_plugin(fn: Callable[..., Any], args: tuple) -> Any:
    from distributed.diagnostics.plugin import WorkerPlugin

    class Initializer(WorkerPlugin):
        """Per worker process, once: ``fn(*args)``."""

        def __init__(self, fn: Callable[..., Any], args: tuple):
            self.fn, self.args = fn, args

        def setup(self, worker: Any) -> None:
            self.fn(*self.args)

    return Initializer(fn, args)
