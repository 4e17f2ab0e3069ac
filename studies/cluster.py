"""Ray for the commands that spread work over machines: connect, count slots, run tasks.

``miil sweep --ray`` and ``miil study --sim physics --ray`` use these; neither imports Ray unless
asked, and Ray is an optional extra (``pip install 'miil-jax[ray]'``). A local cluster started here
binds to 127.0.0.1 (nothing leaves the machine); ``address="auto"`` joins a running cluster first.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

__all__ = ["RayMissing", "RayUnreachable", "run_tasks", "slots", "start", "stop"]

CONNECT_TIMEOUT_S = 5.0  # how long `start` waits for a cluster's address to answer at all


class RayMissing(ImportError):
    """Ray is not installed; the message says how to install it."""


class RayUnreachable(RayMissing, ValueError):
    """Nothing answers at the cluster address given (``--ray HOST:PORT``); the message says what to do.

    A ``ValueError`` (a bad option, as the commands report one) and a ``RayMissing`` (Ray cannot be
    used: callers that turn that into their own one-line error do so for this too)."""


def _check_reachable(address: str) -> None:
    """A ``HOST:PORT`` (or ``ray://HOST:PORT``) address answers a TCP connection, asked before Ray is:
    Ray's own failure for a closed port is a token-authentication message naming another address."""
    import socket

    where = address.removeprefix("ray://")
    host, sep, port = where.rpartition(":")
    if not sep or not host or not port.isdigit():
        return  # not HOST:PORT: Ray's own parsing says what it makes of it
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except (OSError, OverflowError) as e:
        reason = " ".join(str(getattr(e, "strerror", None) or e).split())
        raise RayUnreachable(
            f"--ray {address}: no Ray cluster answers there ({reason}); start one there (`ray start "
            "--head`, its address printed), or pass --ray auto for a local one"
        ) from None


def _ray():
    try:
        import ray
    except ImportError:
        raise RayMissing("--ray needs Ray: pip install 'miil-jax[ray]'") from None
    return ray


def start(address: str) -> bool:
    """Connects to Ray: ``"auto"`` a running cluster, else a new local one on 127.0.0.1; any other
    value is a cluster's address. Returns whether this call started Ray (and so must shut it down
    with ``stop``)."""
    ray = _ray()
    if ray.is_initialized():
        return False
    if address == "auto":
        try:
            ray.init(address="auto")
        except ConnectionError:
            ray.init(include_dashboard=False, _node_ip_address="127.0.0.1")
    else:
        _check_reachable(address)
        ray.init(address=address)
    return True


def stop(started: bool) -> None:
    """Shuts Ray down where ``start`` started it."""
    if started:
        _ray().shutdown()


def slots() -> tuple[int, bool]:
    """Task slots of the cluster (its GPUs, else its CPUs) and whether they are GPUs."""
    resources = _ray().cluster_resources()
    gpus = int(resources.get("GPU", 0))
    return max(1, gpus or int(resources.get("CPU", 1))), gpus > 0


def run_tasks(fn: Callable, payloads: Iterable, on_done: Callable, *, gpus: bool = False, retries: int = 3):
    """Runs ``fn(payload)`` for every payload as Ray tasks (one CPU, or one GPU, each) and calls
    ``on_done(index, result)`` in the driver as each returns, in the order they finish.

    A task whose worker process dies is run again, up to ``retries`` times (Ray's own retry: the
    task must be a pure function of its payload); an exception inside ``fn`` is raised here. Tasks
    still pending when this returns early (an exception, Ctrl-C) are cancelled."""
    ray = _ray()
    task = ray.remote(num_cpus=1, num_gpus=1 if gpus else 0, max_retries=retries)(fn)
    pending = {task.remote(p): i for i, p in enumerate(payloads)}
    try:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            index = pending.pop(done[0])
            on_done(index, ray.get(done[0]))
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
