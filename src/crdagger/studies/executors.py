"""Where a study's child runs execute: inline, a local process pool, or Ray.

An executor runs ``fn(arg)`` for submitted jobs and hands back whichever finishes first, so the
driver can start a job as soon as its inputs exist (a variant's training after its corrections
were collected). ``fn`` must be importable at module level (spawned processes and Ray workers
import it by name); its exceptions come back as values, never kill the driver.

* :class:`InlineExecutor` — in the driver process, one job at a time (``workers == 1``: no
  process start-up cost, and what the tests use).
* :class:`ProcessExecutor` — ``concurrent.futures.ProcessPoolExecutor`` with the *spawn* start
  method (no forked MLflow/sqlite or torch state); each worker sets torch to one thread.
* :class:`RayExecutor` — ``ray.init(num_cpus=workers)`` here, or ``ray.init(address=...)`` to
  join a running cluster (``--ray-address``, else ``RAY_ADDRESS``); one CPU per job. Workers
  get the driver's ``CRDAGGER_HOME``, ``MLFLOW_TRACKING_URI`` and the tracking switches, so
  every child logs to the same store (on a cluster that must be a tracking *server* every node
  reaches, not a local sqlite file).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

__all__ = [
    "ExecutorUnavailableError",
    "InlineExecutor",
    "ProcessExecutor",
    "RayExecutor",
    "make_executor",
]

# Environment a worker must share with the driver (the workspace and the tracking store).
FORWARDED_ENV = (
    "CRDAGGER_HOME",
    "CRDAGGER_NO_TRACK",
    "MLFLOW_TRACKING_URI",
    "MLFLOW_DISABLE_TELEMETRY",
    "MLFLOW_SQLALCHEMYSTORE_POOLCLASS",
)


class ExecutorUnavailableError(RuntimeError):
    """The chosen executor cannot run here (e.g. Ray is not installed)."""


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


class InlineExecutor:
    """Runs each job in this process when it is waited for."""

    def __init__(self) -> None:
        self._queue: list[tuple[int, Callable, Any]] = []
        self._n = 0

    def submit(self, fn: Callable, arg: Any) -> int:
        self._n += 1
        self._queue.append((self._n, fn, arg))
        return self._n

    def wait_one(self) -> tuple[int, bool, Any]:
        handle, fn, arg = self._queue.pop(0)
        try:
            return handle, True, fn(arg)
        except Exception as e:  # KeyboardInterrupt stops the study
            return handle, False, e

    def close(self) -> None:
        self._queue.clear()


class ProcessExecutor:
    """A spawned process pool of ``workers`` processes."""

    def __init__(self, workers: int) -> None:
        import multiprocessing as mp

        self._pool = ProcessPoolExecutor(
            workers, mp_context=mp.get_context("spawn"), initializer=_init_worker
        )
        self._futures: dict[Future, int] = {}
        self._n = 0

    def submit(self, fn: Callable, arg: Any) -> int:
        self._n += 1
        self._futures[self._pool.submit(fn, arg)] = self._n
        return self._n

    def wait_one(self) -> tuple[int, bool, Any]:
        done, _ = wait(list(self._futures), return_when=FIRST_COMPLETED)
        fut = next(iter(done))
        handle = self._futures.pop(fut)
        exc = fut.exception()
        return (handle, False, exc) if exc is not None else (handle, True, fut.result())

    def close(self) -> None:
        for f in self._futures:
            f.cancel()
        self._pool.shutdown(wait=True, cancel_futures=True)


def _ray_call(fn: Callable, arg: Any) -> Any:
    _init_worker()
    return fn(arg)


class RayExecutor:
    """Ray tasks, one CPU each, on a local Ray started here or on the running cluster at
    ``address`` (None: ``RAY_ADDRESS``'s, if set). A cluster joined is left running at close."""

    def __init__(self, workers: int, address: str | None = None) -> None:
        try:
            import ray
        except ImportError:
            raise ExecutorUnavailableError(
                "--executor ray needs Ray, which is not installed: `pip install ray` (or use "
                "--executor local)"
            ) from None
        self._ray = ray
        env = {k: os.environ[k] for k in FORWARDED_ENV if k in os.environ}
        self._started = not ray.is_initialized()
        if self._started:
            kw: dict[str, Any] = {"runtime_env": {"env_vars": env}, "include_dashboard": False}
            if address is not None:
                kw["address"] = address
            elif not os.environ.get("RAY_ADDRESS"):
                # "local": without it ray.init joins whatever `ray start` recorded last (even a
                # head that has died), and a cluster's size is its own, not num_cpus
                kw.update(address="local", num_cpus=workers)
            ray.init(**kw, log_to_driver=False)
        self._remote = ray.remote(num_cpus=1, max_retries=0)(_ray_call)
        self._refs: dict[Any, int] = {}
        self._n = 0

    def submit(self, fn: Callable, arg: Any) -> int:
        self._n += 1
        self._refs[self._remote.remote(fn, arg)] = self._n
        return self._n

    def wait_one(self) -> tuple[int, bool, Any]:
        ray = self._ray
        [ref], _ = ray.wait(list(self._refs), num_returns=1)
        handle = self._refs.pop(ref)
        try:
            return handle, True, ray.get(ref)
        except ray.exceptions.RayTaskError as e:
            cause = e.as_instanceof_cause()
            return handle, False, cause if isinstance(cause, Exception) else e
        except Exception as e:
            return handle, False, e

    def close(self) -> None:
        for ref in self._refs:
            self._ray.cancel(ref, force=True)
        self._refs.clear()
        if self._started:
            self._ray.shutdown()


def make_executor(kind: str, workers: int, ray_address: str | None = None):
    """``local`` (inline for one worker, else a spawned pool) or ``ray`` (on ``ray_address``'s
    cluster if given)."""
    if kind == "ray":
        return RayExecutor(workers, ray_address)
    if kind != "local":
        raise ValueError(f"executor must be local or ray, got {kind!r}")
    if ray_address is not None:
        raise ValueError("a Ray address needs the ray executor")
    return InlineExecutor() if workers == 1 else ProcessExecutor(workers)
