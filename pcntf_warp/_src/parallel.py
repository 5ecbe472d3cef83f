"""Episode-parallel work over local worker processes or a Ray cluster, with results that do not depend on the
number of workers.

:func:`map_shards` cuts a list of items into contiguous chunks and calls a picklable, pure, module-level function
``fn(chunk, start, report, *args)`` on each: ``chunk`` is ``items[start:start + len(chunk)]``, so every item knows its
global index (use it, never the chunk or the worker, to derive per-item seeds and noise counters) and
``report(k)`` advances the caller's progress by ``k`` units. The chunk results come back in item order, whichever
worker ran them and whenever they finished. With ``workers=1`` and no Ray address the function runs once, in this
process, on all items (the serial path); ``fn`` must give the same per-item results whatever the chunking.

- Local workers are ``spawn``-ed processes (:class:`concurrent.futures.ProcessPoolExecutor`); each shares the
  machine's cores with the others (``PCNTF_THREADS`` is set to cores / workers in each unless already set) and
  ignores Ctrl-C, which the parent handles by terminating them. While workers run, SIGTERM to the parent unwinds it
  like Ctrl-C (it raises ``SystemExit(143)``: outputs are rolled back, the workers terminated; one that lands inside
  the pool's own waits is raised as the wait returns, within 0.1 s: :func:`_sigterm_deferred`), and a worker whose
  parent is gone (killed with SIGKILL, say) exits within :data:`ORPHAN_CHECK_S`. Warp compiles kernels into a
  cache shared by all processes: pass ``warm``, a callable run in the parent before any worker starts, that loads
  (and so compiles) every Warp module the workers will use, so that they only ever read finished cache entries.
- ``ray_address`` runs the chunks as Ray tasks: ``"auto"`` or ``"ray://host:10001"`` / ``"host:6379"`` joins a
  running cluster, ``"local"`` starts a private single-machine Ray (for testing). Ray is an optional extra
  (``pip install 'pcntf-warp[ray]'``) and is imported only here, only when an address is given.

A failing chunk raises its original exception type in the parent with the failing items named in the message
(:func:`map_items` names the exact item); the other workers are stopped.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time

from .errors import ArgumentError

#: How long joining a Ray cluster may take before the address is reported unreachable [s].
RAY_CONNECT_TIMEOUT_S = 20.0

#: How often a local worker checks that its parent is still alive [s].
ORPHAN_CHECK_S = 1.0

#: The exit status of a parent stopped by SIGTERM while its workers ran (the shell's 128 + signal number).
EXIT_TERMINATED = 128 + signal.SIGTERM

RAY_MISSING = ("--ray-address needs Ray, which is not installed: install the optional extra with "
               "`pip install 'pcntf-warp[ray]'` (or `pip install 'ray[default]==2.61.0'`)")


def check_workers(workers) -> int:
    """``workers`` as an int >= 1, or :class:`ArgumentError`."""
    ok = isinstance(workers, int) and not isinstance(workers, bool) and workers >= 1
    if not ok:
        raise ArgumentError(f"workers must be an integer >= 1, got {workers!r}")
    return workers


def chunk_ranges(n: int, chunks: int) -> list[tuple[int, int]]:
    """``range(n)`` cut into at most ``chunks`` contiguous ``(start, stop)`` pieces of near-equal size."""
    chunks = max(1, min(chunks, n))
    base, extra = divmod(n, chunks)
    out, start = [], 0
    for i in range(chunks):
        stop = start + base + (1 if i < extra else 0)
        out.append((start, stop))
        start = stop
    return out


def map_shards(fn, items, *args, workers: int | None = None, ray_address: str | None = None,
               chunks: int | None = None, progress=None, warm=None, what: str = "item") -> list:
    """``[fn(items[a:b], a, report, *args) for (a, b) in chunks]``, computed by ``workers`` processes (default 1:
    serially, in this process) or by Ray tasks at ``ray_address``; see the module docstring and :class:`Workers`
    (which keeps the workers for several calls)."""
    with Workers(workers, ray_address, warm) as pool:
        return pool.map_shards(fn, items, *args, chunks=chunks, progress=progress, what=what)


class Workers:
    """Worker processes (or a Ray connection) kept for several :meth:`map_shards` calls.

    ``Workers(1)`` (the default) runs everything serially in this process. Local processes start at the first call
    that has more than one chunk (or on entering the ``with`` block, when ``preload`` names modules for them to import
    while the caller prepares the work), after ``warm()``; leaving the ``with`` block shuts them down (at once, on an
    exception or Ctrl-C). With ``ray_address``, ``workers`` is the number of tasks per call (default: the
    cluster's CPUs).
    """

    def __init__(self, workers: int | None = None, ray_address: str | None = None, warm=None,
                 preload: tuple[str, ...] = ()):
        if workers is not None:
            check_workers(workers)
        if ray_address is not None and (not isinstance(ray_address, str) or not ray_address.strip()):
            raise ArgumentError(f"--ray-address must be 'local', 'auto', HOST:PORT or ray://HOST:PORT, got "
                                f"{ray_address!r}")
        if ray_address is not None:
            import_ray()  # a missing extra is reported before any work starts
        self.workers, self.ray_address, self.warm, self.preload = workers, ray_address, warm, tuple(preload)
        self._pool = self._queue = self._ray = None
        self._closed = self._ray_started = False
        self._holds_sigterm = False  # whether this object's pool counts in _SIGTERM_HOLDERS

    @property
    def serial(self) -> bool:
        """True when every call runs in this process."""
        return self.ray_address is None and (self.workers or 1) == 1

    def __enter__(self):
        if self.ray_address is not None:
            ray = import_ray()
            self._ray_started = not ray.is_initialized()
            _ray_init(ray, self.ray_address)
            self._ray = ray
        elif not self.serial and self.preload:
            # start the workers now: they import while the caller prepares the work
            try:
                pool = self._local(self.workers)
                with _sigterm_deferred():  # submit starts the worker processes
                    for _ in range(self.workers):
                        pool.submit(_preload, self.preload)
            except BaseException:  # __exit__ does not run when __enter__ fails
                self.close(kill=True)
                raise
        return self

    def __exit__(self, kind, exc, tb):
        self.close(kill=kind is not None)
        return False

    def close(self, kill: bool = False) -> None:
        """Shut the local workers down (``kill``: terminate them now)."""
        self._closed = True
        pool, self._pool = self._pool, None
        if pool is not None:
            try:
                if kill:
                    _kill_pool(pool)
                else:
                    pool.shutdown(wait=True)
            except BaseException:  # SIGTERM or Ctrl-C while waiting for the workers to finish
                _kill_pool(pool)
                raise
            finally:
                self._restore_sigterm()
        if self._queue is not None:
            self._queue.close()
            self._queue.join_thread()
            self._queue = None
        ray, self._ray = self._ray, None
        if ray is not None and self._ray_started:
            ray.shutdown()

    def map_shards(self, fn, items, *args, chunks: int | None = None, progress=None, what: str = "item") -> list:
        """``[fn(items[a:b], a, report, *args) for (a, b) in chunks]`` in item order (see the module docstring);
        ``chunks`` defaults to the number of workers."""
        if self._closed:
            raise RuntimeError("these Workers were closed")
        items = list(items)
        progress = progress or (lambda k: None)
        if not items:
            return []
        if self._ray is not None:
            return _run_ray(self._ray, fn, items, args, self.workers, chunks, progress, what)
        if self.ray_address is not None:
            raise RuntimeError("Workers with a Ray address must be entered (`with Workers(...) as w:`)")
        workers = self.workers or 1
        ranges = chunk_ranges(len(items), chunks or workers)
        if workers == 1 or len(ranges) == 1:
            return [_call(fn, items, a, b, args, progress, what) for a, b in ranges]
        try:
            return _run_local(self._local(workers), self._queue, fn, items, ranges, args, progress, what)
        except BaseException:
            self.close(kill=True)
            raise

    def _local(self, workers: int):
        if self._pool is None:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            from .runtime import default_threads

            if self.warm is not None:
                self.warm()
            ctx = mp.get_context("spawn")
            self._queue = ctx.Queue()
            threads = max(1, default_threads() // workers)
            self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                             initargs=(self._queue, threads, os.getpid()))
            self._holds_sigterm = _hold_sigterm()
        return self._pool

    def _restore_sigterm(self) -> None:
        if self._holds_sigterm:
            self._holds_sigterm = False
            _release_sigterm()


# SIGTERM while local pools exist: the number of pools that hold the handler, and what it replaced
_SIGTERM_HOLDERS = 0
_SIGTERM_BEFORE = None


def _hold_sigterm() -> bool:
    """From the first live pool to the last, SIGTERM raises ``SystemExit``, so that the caller unwinds (rolling its
    outputs back) and the workers are terminated, where the default action would kill this process and leave them
    running. Only from the main thread (where Python runs signal handlers) and only over the default action: a
    handler of the caller's own is kept. True when this pool counts as a holder."""
    global _SIGTERM_HOLDERS, _SIGTERM_BEFORE

    if threading.current_thread() is not threading.main_thread():
        return False
    if _SIGTERM_HOLDERS == 0:
        current = signal.getsignal(signal.SIGTERM)
        if current is signal.SIG_DFL:
            _SIGTERM_BEFORE = signal.signal(signal.SIGTERM, _raise_terminated)
        elif current is not _raise_terminated:  # ours is still there when the last pool closed off the main thread
            return False
    _SIGTERM_HOLDERS += 1
    return True


def _release_sigterm() -> None:
    global _SIGTERM_HOLDERS

    _SIGTERM_HOLDERS -= 1
    if _SIGTERM_HOLDERS == 0 and threading.current_thread() is threading.main_thread():
        if signal.getsignal(signal.SIGTERM) is _raise_terminated:
            signal.signal(signal.SIGTERM, _SIGTERM_BEFORE)


# SIGTERM that arrived while the main thread was inside the pool's own bookkeeping (_sigterm_deferred)
_DEFERRING = 0
_DEFERRED = False


def _raise_terminated(signum, frame):
    global _DEFERRED

    if _DEFERRING:
        _DEFERRED = True  # raised where the main thread leaves the pool's code (_sigterm_deferred)
        return
    raise SystemExit(EXIT_TERMINATED)


@contextlib.contextmanager
def _sigterm_deferred():
    """Hold a SIGTERM that arrives inside back until the block ends, then raise it (``SystemExit(143)``).

    Why: :func:`concurrent.futures.wait` acquires every future's lock one after another (``_AcquireFutures``), and
    an exception raised between two acquisitions (a signal handler runs between any two bytecodes) leaves the
    acquired ones locked for good. The pool's manager thread then blocks marking those futures failed when the
    workers are killed, and the interpreter's exit, which joins that thread, hangs. Only the main thread defers
    (signal handlers run there); a block lasts one ``wait`` of at most 0.1 s. A held SIGTERM is raised even when
    the block ends by another exception (chained to it), so that it is never lost nor left for a later pool."""
    global _DEFERRING, _DEFERRED

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _DEFERRING += 1
    try:
        yield
    finally:
        _DEFERRING -= 1
        if _DEFERRED and not _DEFERRING:
            _DEFERRED = False
            raise SystemExit(EXIT_TERMINATED)


def map_items(fn, items, *args, **kwargs) -> list:
    """``[fn(item, index, *args) for index, item in enumerate(items)]`` through :func:`map_shards` (same keywords);
    one progress unit per item, and an error names the exact item that failed."""
    return [r for part in map_shards(_each, items, fn, args, **kwargs) for r in part]


def _each(chunk, start, report, fn, args):
    out = []
    for i, item in enumerate(chunk):
        try:
            out.append(fn(item, start + i, *args))
        except Exception as exc:
            exc._pcntf_item = start + i  # read by _name_failure in the worker that runs this
            raise
        report(1)
    return out


def _describe(items, a: int, b: int, what: str, exc=None) -> str:
    i = getattr(exc, "_pcntf_item", None)
    if i is not None and a <= i < b:
        return f"{what} {i} ({_short(items[i])})"
    if b - a == 1:
        return f"{what} {a} ({_short(items[a])})"
    return f"{what}s {a}..{b - 1} (first {_short(items[a])})"


def _short(item, limit: int = 120) -> str:
    text = repr(item)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _name_failure(exc: BaseException, where: str) -> BaseException:
    """``exc`` with ``where`` prefixed to its message (same type, so the caller's handling is unchanged)."""
    if getattr(exc, "_pcntf_named", False):
        return exc
    message = f"failed on {where}: {exc}" if str(exc) else f"failed on {where}: {type(exc).__name__}"
    try:
        exc.args = (message,)
    except Exception:  # noqa: BLE001 - an exception type with read-only args keeps its message
        pass
    exc._pcntf_named = True
    return exc


def _call(fn, items, a, b, args, report, what):
    try:
        return fn(items[a:b], a, report, *args)
    except Exception as exc:
        raise _name_failure(exc, _describe(items, a, b, what, exc)) from None


# --- local processes ----------------------------------------------------------------------------------------------

_queue = None  # in a local worker: where report(k) goes


def _init_worker(queue, threads: int, parent: int) -> None:
    global _queue
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and terminates the workers
    os.environ.setdefault("PCNTF_THREADS", str(threads))
    _queue = queue
    # the parent's pid comes from the parent: one killed before this line ran is then noticed too
    threading.Thread(target=_exit_with_parent, args=(parent,), daemon=True, name="pcntf-orphan-check").start()


def _exit_with_parent(parent: int) -> None:
    """Exit this worker once its parent is gone (then it is re-parented): a parent killed without a chance to
    terminate its workers (SIGKILL, a crash) would otherwise leave them computing chunks nobody collects."""
    while True:
        time.sleep(ORPHAN_CHECK_S)
        if os.getppid() != parent:
            os._exit(1)


def _preload(modules) -> None:
    import importlib

    for name in modules:
        importlib.import_module(name)
    init_warp = importlib.import_module("pcntf_warp._src.runtime").init_warp
    init_warp()


def _report_to_queue(k) -> None:
    _queue.put(int(k))


def _local_chunk(fn, chunk, start, args, what):
    try:
        return fn(chunk, start, _report_to_queue, *args)
    except Exception as exc:
        raise _portable(_name_failure(exc, _describe(_Offset(chunk, start), start, start + len(chunk), what, exc))
                        ) from None


def _portable(exc: BaseException) -> BaseException:
    """``exc`` if it survives pickling (to reach the parent), else a :class:`RuntimeError` with its message."""
    import pickle

    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001 - an exception type whose constructor needs more than its message
        return RuntimeError(f"{type(exc).__name__}: {exc}")


class _Offset:
    """``items[i]`` for global indices ``i`` of a chunk starting at ``start``."""

    def __init__(self, chunk, start):
        self.chunk, self.start = chunk, start

    def __getitem__(self, i):
        return self.chunk[i - self.start]


def _run_local(pool, queue, fn, items, ranges, args, progress, what):
    from concurrent.futures import FIRST_COMPLETED, wait
    from queue import Empty

    def drain():
        while True:
            try:
                progress(queue.get_nowait())
            except Empty:
                return

    # on an error the caller kills the pool (Workers.map_shards), which fails the pending chunks: they are not
    # cancelled here (see _kill_pool)
    with _sigterm_deferred():
        futures = [pool.submit(_local_chunk, fn, items[a:b], a, args, what) for a, b in ranges]
    pending = set(futures)
    while pending:
        with _sigterm_deferred():  # the report queue's get takes a lock too
            done, pending = wait(pending, timeout=0.1, return_when=FIRST_COMPLETED)
            errors = [f.exception() for f in done]
            drain()
        for exc in errors:
            if exc is not None:
                raise exc
    time.sleep(0.05)  # reports put just before a chunk returned may still be in the pipe
    with _sigterm_deferred():
        drain()
        return [f.result() for f in futures]


def _kill_pool(pool) -> None:
    """Stop every worker of ``pool`` now (on an error in one chunk, Ctrl-C or SIGTERM in the parent).

    Pending chunks are left to the pool: once it sees its workers die it fails them and closes its call queue's
    read end, so that the feeder thread, blocked writing a chunk that no worker will read, fails instead of waiting.
    They are not cancelled first: CPython 3.11's clean-up (``terminate_broken``) then stops at the first cancelled
    future (``InvalidStateError``) before that close, and a chunk larger than the pipe's buffer hung the
    interpreter's exit (``pcntf eval nav`` stopped by SIGTERM with more scene batches than workers stayed alive,
    its workers gone). A second SIGTERM meanwhile waits until the workers are stopped (:func:`_sigterm_deferred`)."""
    with _sigterm_deferred():
        _stop_workers(pool)


def _stop_workers(pool) -> None:
    processes = list((getattr(pool, "_processes", None) or {}).values())
    for p in processes:
        if p.is_alive():
            p.terminate()
    for p in processes:
        p.join(timeout=5)
        if p.is_alive():
            p.kill()
            p.join(timeout=5)
    # A worker killed while sending a large result leaves half a message in the result pipe, and the pool's
    # manager thread would wait for the rest forever (hanging the interpreter's exit): this process holds the
    # pipe's other write end, so closing it turns the wait into end-of-file, which the pool treats as broken.
    writer = getattr(getattr(pool, "_result_queue", None), "_writer", None)
    if writer is not None:
        try:
            writer.close()
        except OSError:
            pass
    pool.shutdown(wait=False)


# --- Ray ----------------------------------------------------------------------------------------------------------

def import_ray():
    """The ``ray`` module, or :class:`ArgumentError` naming the missing extra and how to install it."""
    try:
        import ray
    except ImportError:
        raise ArgumentError(RAY_MISSING) from None
    return ray


def _ray_init(ray, address: str):
    """Join the cluster at ``address`` (``"local"``: start a private one) within :data:`RAY_CONNECT_TIMEOUT_S`."""
    import logging

    if ray.is_initialized():
        return
    kwargs = {"logging_level": logging.ERROR, "log_to_driver": False, "include_dashboard": False}
    if address == "local":
        ray.init(num_cpus=os.cpu_count() or 1, **kwargs)
        return
    # bounded waits while joining: Ray otherwise retries an unreachable GCS for minutes
    os.environ.setdefault("RAY_gcs_rpc_server_connect_timeout_s", str(int(RAY_CONNECT_TIMEOUT_S)))
    os.environ.setdefault("RAY_gcs_rpc_server_reconnect_timeout_s", str(int(RAY_CONNECT_TIMEOUT_S)))
    _check_reachable(address)
    try:
        ray.init(address=address, **{k: v for k, v in kwargs.items() if k != "include_dashboard"})
    except Exception as exc:  # noqa: BLE001 - ConnectionError, RuntimeError, TimeoutError ... from Ray
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ArgumentError(f"cannot join the Ray cluster at --ray-address {address!r}: {first}") from None


def _check_reachable(address: str) -> None:
    """Fail fast (bounded wait) when ``[ray://]host:port`` accepts no TCP connection; ``auto`` is left to Ray."""
    import socket

    target = address[len("ray://"):] if address.startswith("ray://") else address
    if address == "auto" or ":" not in target:
        return
    host, _, port = target.rpartition(":")
    try:
        port_n = int(port)
    except ValueError:
        raise ArgumentError(f"--ray-address must be 'local', 'auto', HOST:PORT or ray://HOST:PORT, got "
                            f"{address!r}") from None
    try:
        with socket.create_connection((host, port_n), timeout=min(5.0, RAY_CONNECT_TIMEOUT_S)):
            pass
    except OSError as exc:
        raise ArgumentError(f"cannot reach the Ray cluster at --ray-address {address!r} "
                            f"({type(exc).__name__}: {exc}); start it with `ray start --head` or check the "
                            f"address") from None


class _Counter:
    def __init__(self):
        self.n = 0

    def __call__(self, k):
        self.n += int(k)


def _ray_chunk(fn, chunk, start, what, *args):
    import ray

    # a task shards its Warp launches over the CPUs Ray gave it, not over the whole node
    cpus = ray.get_runtime_context().get_assigned_resources().get("CPU", 1)
    os.environ["PCNTF_THREADS"] = str(max(1, int(cpus)))
    report = _Counter()
    try:
        result = fn(chunk, start, report, *args)
    except Exception as exc:
        raise _portable(_name_failure(exc, _describe(_Offset(chunk, start), start, start + len(chunk), what, exc))
                        ) from None
    return result, report.n


def _run_ray(ray, fn, items, args, workers, chunks, progress, what):
    if chunks is None:
        chunks = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
    ranges = chunk_ranges(len(items), chunks)
    remote = ray.remote(_ray_chunk)
    shared = [ray.put(a) for a in args]  # large arguments go to the object store once, not once per task
    refs = [remote.remote(fn, items[a:b], a, what, *shared) for a, b in ranges]  # top-level refs arrive resolved
    results = [None] * len(refs)
    index = {r: i for i, r in enumerate(refs)}
    pending = list(refs)
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for r in done:
                try:
                    result, units = ray.get(r)
                except ray.exceptions.RayTaskError as exc:
                    raise _unwrap_ray(exc) from None
                results[index[r]] = result
                progress(units)
        return results
    except BaseException:
        for r in pending:
            ray.cancel(r, force=True)
        raise


def _unwrap_ray(exc):
    """The task's own exception (same type and message as in the task) from a ``RayTaskError``."""
    original = getattr(exc, "cause", None)
    if isinstance(original, BaseException):
        return original
    try:
        return exc.as_instanceof_cause()
    except Exception:  # noqa: BLE001 - fall back to Ray's own error
        return exc
