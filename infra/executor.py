"""One executor for every batch of independent tasks: the tasks of a sweep, the tiles of a large
trace, the seeds of a training benchmark.

The backends give the same results for the same tasks, because a task is a pure call of a
module-level function on plain arguments (everything random in it is seeded by its arguments):

- **Ray** (the default): a local Ray started in-process with ``num_cpus`` (default all cores; no
  dashboard), or an existing cluster at ``address`` (started with ``ray start --head``; every
  node needs sinroute installed). Each task runs in a fresh worker process (``max_calls=1``),
  so its peak memory is its own, and a worker that dies mid-task (killed, out of memory) is
  retried up to ``retries`` times on another.
- **serial**: in this process, one task after another, for debugging (a task that kills its
  process kills the batch; peak memory is this process's so far).
- **processes**: a pool of ``num_cpus`` fresh Python processes on this machine (``spawn``),
  reused across the batch's tasks: no cluster to start and stop (Ray's start, its workers and its
  shutdown take about 9 s on 2 cores), for a few long tasks of one command, as the learners of
  one ``sinroute train``. A worker that dies fails the batch's tasks not finished (no retries).

A task that raises does not stop the others: its result carries the error line. Results come
back in the order of the tasks; a progress bar counts finished tasks.
"""

from __future__ import annotations

import contextlib
import os
import resource
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from .errors import InputError, SinrouteError


@dataclass(frozen=True)
class TaskResult:
    """The outcome of one task: ``value`` when ``ok``, else ``error`` (one line); wall time [s],
    peak resident memory of the process that ran it [MB], and the attempts Ray needed."""

    ok: bool
    value: Any
    error: str | None
    seconds: float
    peak_mb: float
    attempts: int = 1


def _error_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if isinstance(exc, SinrouteError) else f"{type(exc).__name__}: {text}"


def run_task(function: Callable, args: tuple, kwargs: dict) -> TaskResult:
    """Call ``function(*args, **kwargs)`` and time it; exceptions become the result's error."""
    from .fileio import outside_transaction

    started = time.perf_counter()
    try:
        with outside_transaction():  # in this process or a worker, a task's files land as it writes them
            value, ok, error = function(*args, **kwargs), True, None
    except Exception as exc:  # noqa: BLE001 - a task's failure is data: recorded, the batch goes on
        value, ok, error = None, False, _error_line(exc)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return TaskResult(ok, value, error, time.perf_counter() - started, peak_mb)


def available_cpus() -> int:
    """The cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Refuse, in one line, a ``host:port`` no Ray head answers at (Ray itself retries for minutes)."""
    import socket

    host, _, port = address.rpartition(":")
    if address == "auto" or "://" in address:
        return  # Ray resolves these itself
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError(f"must be HOST:PORT of a Ray head (ray start --head prints it), got {address!r}",
                         key="--address")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        raise InputError(f"no Ray head answers at {address} ({exc.strerror or type(exc).__name__}); start one "
                         f"with ray start --head, or leave --address out for a local Ray", key="--address") from None


class Executor:
    """Runs batches of tasks on Ray or serially (see the module docstring).

    Parameters
    ----------
    backend : ``"ray"`` or ``"serial"``
    num_cpus : int, optional
        Cores of the local Ray (default: all this process may use); not with ``address``.
    address : str, optional
        An existing Ray cluster (``ray start --head`` prints it), e.g. ``"127.0.0.1:6379"``.
    retries : int
        Attempts after a worker dies mid-task (Ray only).
    """

    def __init__(self, backend: str = "ray", *, num_cpus: int | None = None, address: str | None = None,
                 retries: int = 2):
        if backend not in ("ray", "serial", "processes"):
            raise InputError(f"must be 'ray', 'serial' or 'processes', got {backend!r}", key="backend")
        if backend == "serial" and (num_cpus is not None or address is not None):
            raise InputError("a serial run uses no Ray: remove --num-cpus and --address", key="--serial")
        if backend == "processes" and address is not None:
            raise InputError("a pool of local processes joins no cluster: remove --address", key="--address")
        if address is not None and num_cpus is not None:
            raise InputError("--num-cpus sizes a local Ray; a cluster at --address has its own cores",
                             key="--num-cpus")
        if num_cpus is not None and not (isinstance(num_cpus, int) and 1 <= num_cpus <= 4096):
            raise InputError(f"must be an integer from 1 to 4096, got {num_cpus!r}", key="--num-cpus")
        if not (isinstance(retries, int) and 0 <= retries <= 10):
            raise InputError(f"must be an integer from 0 to 10, got {retries!r}", key="retries")
        self.backend, self.num_cpus, self.address, self.retries = backend, num_cpus, address, retries
        self._started_ray = False
        self._warm_up: list = []

    # ---- Ray ------------------------------------------------------------------------------------

    def _ray(self):
        import ray

        if not ray.is_initialized():
            if self.address is not None:
                _check_reachable(self.address)
            if self.address is None:
                _check_address_space()
                _start_reaper()
            options = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
            # ray.init puts its own SIGTERM handler in place of sinroute's (put back after it), and Ray's C++
            # core logs its retries on stderr (twenty lines for an address that answers but is no Ray head),
            # which is kept aside while Ray starts: a refusal is one line
            handlers = _signal_handlers()
            try:
                with _stderr_aside():
                    if self.address is not None:
                        ray.init(address=self.address, **options)
                    else:
                        ray.init(num_cpus=self.num_cpus or available_cpus(), **options)
            except (ConnectionError, RuntimeError, ValueError, TimeoutError) as exc:
                where = f"the Ray cluster at {self.address}" if self.address else "a local Ray"
                raise InputError(f"cannot start or join {where} ({_error_line(exc)[:200]})", key="--address") from None
            except SystemExit as exc:
                import signal

                if exc.code != signal.SIGTERM:
                    raise
                # SIGTERM while Ray started, taken by Ray's handler (sys.exit(15)): handled as the
                # process's own handler would have (sinroute's says "terminated", 143)
                _restore_signal_handlers(handlers)
                handler = handlers.get(signal.SIGTERM)
                if callable(handler):
                    handler(signal.SIGTERM, None)
                raise KeyboardInterrupt from None
            finally:
                _restore_signal_handlers(handlers)
            self._started_ray = True
        return ray

    def start(self) -> None:
        """Start or join Ray now (Ray only; nothing to do otherwise), so that a cluster that cannot
        be joined is refused before the caller writes anything."""
        if self.backend == "ray":
            self._ray()

    def close(self) -> None:
        """Shut down the local Ray this executor started (a joined cluster keeps running)."""
        if self._started_ray:
            import ray

            ray.shutdown()
            self._started_ray = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---- batches ----------------------------------------------------------------------------------

    def map(self, function: Callable, tasks: Sequence[tuple | dict], *, desc: str = "tasks",
            progress: bool | None = None, num_cpus_per_task: float = 1.0,
            fresh_process: bool = True) -> list[TaskResult]:
        """Run ``function`` on every task (a tuple of positional arguments, or a dict of keyword
        arguments); returns their results in the order of ``tasks``. ``fresh_process``: each task
        in a new worker (its own peak memory); False reuses workers, which saves the imports of
        each task (trainings: torch)."""
        return self.submit(function, tasks, desc=desc, progress=progress, num_cpus_per_task=num_cpus_per_task,
                           fresh_process=fresh_process).results()

    def submit(self, function: Callable, tasks: Sequence[tuple | dict], *, desc: str = "tasks",
               progress: bool | None = None, num_cpus_per_task: float = 1.0,
               fresh_process: bool = True) -> "Batch":
        """As :meth:`map`, but returns at once: on Ray the tasks run while the caller goes on, and
        :meth:`Batch.results` waits for them (a serial batch runs in ``results``)."""
        return Batch(self, function, tasks, desc=desc, progress=progress, num_cpus_per_task=num_cpus_per_task,
                     fresh_process=fresh_process)

    def warm_up(self, *modules: str) -> None:
        """Start the local Ray and have each of its workers import ``modules`` now, without
        waiting, so that the first tasks of a later batch (with ``fresh_process=False``) find them
        imported (torch takes seconds). Nothing to do on the serial and processes backends."""
        if self.backend != "ray":
            return
        ray = self._ray()
        remote = ray.remote(num_cpus=1)(_import_modules)
        self._warm_up = [remote.remote(modules) for _ in range(max(1, int(ray.available_resources().get("CPU", 1))))]


@contextlib.contextmanager
def _stderr_aside():
    """The process's standard error (file descriptor 2, where C++ libraries log) in a temporary
    file for the block; put back after it."""
    import sys
    import tempfile

    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, AttributeError, ValueError):  # no stderr to keep aside
        yield
        return
    with tempfile.TemporaryFile() as aside:
        os.dup2(aside.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def _signal_handlers() -> dict:
    """The SIGINT and SIGTERM handlers of this process, when it runs them (the main thread)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}
    return {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}


def _restore_signal_handlers(handlers: dict) -> None:
    import signal

    for sig, handler in handlers.items():
        if handler is not None:
            signal.signal(sig, handler)


#: Address space a local Ray needs per process [bytes]: its raylet and workers reserve about
#: 7-9 GB of virtual memory each (thread stacks, the object store's mapping), used or not.
RAY_ADDRESS_SPACE_BYTES = 16 * 2 ** 30


def _check_address_space() -> None:
    """Refuse, in one line and at once, a local Ray under an address-space limit it cannot start
    in (``ulimit -v``); Ray itself waits 30 s and more and ends in a traceback."""
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY and soft < RAY_ADDRESS_SPACE_BYTES:
        raise InputError(f"the local Ray cannot start under this address-space limit (ulimit -v {soft // 1024} kB; "
                         f"its processes reserve about {RAY_ADDRESS_SPACE_BYTES // 2 ** 30} GB each): run with "
                         f"--serial (in this process, no Ray), or raise the limit", key="--serial")


#: The reaper (:func:`_start_reaper`): a few lines of Python with psutil only, in a process of its
#: own. Ray names each session's folder ``session_<date>_<time>_<micro>_<pid of the driver>``.
_REAPER = r"""
import re, sys, time, psutil
driver = int(sys.argv[1])
mine = re.compile(r"session_\d{4}-\d\d-\d\d_\d\d-\d\d-\d\d_\d+_%d(/|$)" % driver)
try:
    me, parent = psutil.Process(), psutil.Process(driver)
    born = parent.create_time()
except psutil.Error:
    sys.exit(0)
seen = {}
def look(files=False):
    # the driver's Ray: its GCS and raylet name the session in their command line, their children
    # (workers, agents) follow; an agent orphaned by its raylet still writes its logs into the
    # session's folder (files=True: looked for once, at the end)
    found = []
    for q in psutil.process_iter(["cmdline"]):
        try:
            if any(mine.search(a) for a in (q.info["cmdline"] or ())) or (
                    files and any(mine.search(f.path) for f in q.open_files())):
                found += [q] + q.children(recursive=True)
        except psutil.Error:
            pass
    for q in found:
        if q.pid != me.pid:
            seen.setdefault(q.pid, q)
while True:
    try:
        alive = parent.is_running() and parent.create_time() == born and parent.status() != psutil.STATUS_ZOMBIE
    except psutil.Error:
        alive = False
    if not alive:
        break
    look()
    if seen and not any(q.is_running() for q in seen.values()):
        sys.exit(0)  # the driver shut its Ray down itself
    time.sleep(0.5)
look(files=True)
left = [q for q in seen.values() if q.is_running()]
for q in left:
    try:
        q.kill()  # Ray's agents ignore SIGTERM
    except psutil.Error:
        pass
psutil.wait_procs(left, timeout=5)
"""
_reaper = None


def _start_reaper() -> None:
    """Start, before this process starts a local Ray, a process that outlives it by seconds:
    when this process ends in any way (SIGKILL included, which no handler sees), it ends every
    process of the Rays this process started (GCS, raylet, agents, workers), so that none keeps
    running and holding memory. Ray ends most of them itself, but not its agents. The reaper
    ends by itself once those processes are gone (``ray.shutdown()``); one runs at a time."""
    import subprocess
    import sys

    global _reaper
    if _reaper is not None and _reaper.poll() is None:
        return
    _reaper = subprocess.Popen([sys.executable, "-c", _REAPER, str(os.getpid())], stdin=subprocess.DEVNULL,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
                               close_fds=True)


def _import_modules(modules: tuple[str, ...]) -> None:
    import importlib

    for name in modules:
        importlib.import_module(name)


class Batch:
    """Tasks submitted by :meth:`Executor.submit`; :meth:`results` returns their results in the
    order of the tasks, once all have finished."""

    def __init__(self, executor: Executor, function: Callable, tasks: Sequence[tuple | dict], *, desc: str,
                 progress: bool | None, num_cpus_per_task: float, fresh_process: bool):
        self.executor, self.function = executor, function
        self.calls = [((), t) if isinstance(t, dict) else (tuple(t), {}) for t in tasks]
        self.desc, self.progress = desc, progress
        self.pending: dict = {}
        self.pool = None
        if self.calls and executor.backend == "processes":
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            workers = min(len(self.calls), executor.num_cpus or available_cpus())
            self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                            initializer=_pool_worker_setup)
            try:
                self.pending = {self.pool.submit(_pool_task, function, args, kwargs): index
                                for index, (args, kwargs) in enumerate(self.calls)}
            except BaseException:  # interrupted or terminated while the pool starts
                self._end_pool()
                raise
        if self.calls and executor.backend == "ray":
            ray = executor._ray()
            remote = ray.remote(max_calls=1 if fresh_process else 0, max_retries=executor.retries,
                                retry_exceptions=False, num_cpus=num_cpus_per_task)(run_task)
            self.pending = {remote.remote(function, args, kwargs): index
                            for index, (args, kwargs) in enumerate(self.calls)}

    def abort(self) -> None:
        """Stop the batch's tasks now (an interrupted or terminated caller): a pool's processes end,
        Ray's tasks are cancelled; a serial batch has not started."""
        if self.pool is not None:
            self._end_pool()
        elif self.pending and self.executor.backend == "ray":
            import ray

            for ref in self.pending:
                ray.cancel(ref, force=True)

    def finished(self) -> int | None:
        """How many tasks have finished so far, without waiting; None on the serial backend (its
        tasks run in :meth:`results`)."""
        if not self.calls:
            return 0
        if self.executor.backend == "serial":
            return None
        if self.pool is not None:
            return sum(future.done() for future in self.pending)
        import ray

        done, _ = ray.wait(list(self.pending), num_returns=len(self.pending), timeout=0)
        return len(done)

    def results(self) -> list[TaskResult]:
        from tqdm.auto import tqdm

        if not self.calls:
            return []  # nothing to run: no Ray was started
        results: list[TaskResult | None] = [None] * len(self.calls)
        bar = tqdm(total=len(self.calls), desc=self.desc, unit="task",
                   disable=None if self.progress is None else not self.progress)
        try:
            if self.executor.backend == "serial":
                for index, (args, kwargs) in enumerate(self.calls):
                    results[index] = run_task(self.function, args, kwargs)
                    bar.update(1)
                return results
            if self.pool is not None:
                return self._pool_results(results, bar)
            import ray

            retries = self.executor.retries
            pending = self.pending
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    index = pending.pop(ref)
                    try:
                        results[index] = ray.get(ref)
                    except Exception as exc:  # noqa: BLE001 - the worker died more often than retried
                        results[index] = TaskResult(False, None, f"the worker running this task died "
                                                    f"{retries + 1} times ({_error_line(exc)[:200]})", 0.0, 0.0,
                                                    retries + 1)
                    bar.update(1)
            return results
        finally:
            bar.close()

    def _pool_results(self, results: list, bar) -> list[TaskResult]:
        from concurrent.futures import as_completed

        try:
            for future in as_completed(self.pending):
                index = self.pending[future]
                try:
                    results[index] = future.result()
                except Exception as exc:  # noqa: BLE001 - the worker process died (BrokenProcessPool)
                    results[index] = TaskResult(False, None, f"the process running this task died "
                                                f"({_error_line(exc)[:200]})", 0.0, 0.0, 1)
                bar.update(1)
        except BaseException:  # interrupted or terminated: the pool's processes end with this one
            self._end_pool()
            raise
        self.pool.shutdown(wait=True)
        return results

    def _end_pool(self, grace_s: float = 10.0) -> None:
        """Stop the pool's processes now: SIGTERM (each removes its temporary files on the way
        out, :func:`_pool_worker_setup`), SIGKILL for one still there after ``grace_s``; the tasks
        not started are dropped. Without it this process would wait at its exit for the tasks
        still running."""
        processes = list((getattr(self.pool, "_processes", None) or {}).values())
        for process in processes:
            if process.is_alive():
                process.terminate()
        for process in processes:
            process.join(grace_s)
            if process.is_alive():
                process.kill()
                process.join(grace_s)
        self.pool.shutdown(wait=False, cancel_futures=True)


class _PoolTerminated(BaseException):
    """SIGTERM in a process of a ``processes`` pool, raised inside its task."""


_IN_POOL_TASK = False


def _pool_task(function: Callable, args: tuple, kwargs: dict) -> TaskResult:
    """:func:`run_task` in a process of a pool; on SIGTERM the process ends (143) once the
    exception has passed through the task, whose temporary files are removed on its way."""
    global _IN_POOL_TASK
    _IN_POOL_TASK = True
    try:
        return run_task(function, args, kwargs)
    except _PoolTerminated:
        os._exit(143)
    finally:
        _IN_POOL_TASK = False


def _pool_worker_setup() -> None:
    """In each process of a ``processes`` pool: SIGTERM ends it (through its task, if it runs
    one: :func:`_pool_task`), and on Linux the kernel sends SIGTERM when the parent dies, so that
    no task outlives the command."""
    import signal

    def terminated(signum, frame):
        if not _IN_POOL_TASK:
            os._exit(143)
        raise _PoolTerminated()

    signal.signal(signal.SIGTERM, terminated)
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the parent's _end_pool still ends them
        pass


def executor_from_options(serial: bool = False, num_cpus: int | None = None, address: str | None = None) -> Executor:
    """The executor of the command-line options ``--serial``, ``--num-cpus``, ``--address``."""
    return Executor("serial" if serial else "ray", num_cpus=num_cpus, address=address)


def first_error(results: Iterable[TaskResult]) -> str | None:
    """The first failed task's error line, or None when every task succeeded."""
    return next((r.error for r in results if not r.ok), None)
