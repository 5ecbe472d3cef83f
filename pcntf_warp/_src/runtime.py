"""Warp runtime: initialisation, device names and CPU thread sharding.

A Warp launch on ``"cpu"`` runs its threads one after another on a single core but releases the GIL, so a
batch is split into contiguous shards launched from a small thread pool, one shard per core. On CUDA a single
launch already uses the whole device and no sharding happens.
"""

from __future__ import annotations

import contextlib
import numbers
import os
from concurrent.futures import ThreadPoolExecutor, wait
from functools import lru_cache

from .errors import ArgumentError

#: What Warp's native library prints on every start on a machine without an NVIDIA driver (not a problem here:
#: CPU devices work and CUDA devices are reported missing when asked for).
_NO_DRIVER_NOTICE = b"Could not find or load the NVIDIA CUDA driver"


@lru_cache(maxsize=1)
def init_warp():
    """Import and initialise Warp once, quietly; return the module (``PCNTF_WARP_DEBUG=1``: debug builds of the
    kernels, with bounds checks).

    The native library writes a notice straight to file descriptor 2 when no CUDA driver exists, which would
    break the one-line error contract of the command line; that notice alone is filtered out, anything else
    the initialisation prints is passed on.
    """
    import tempfile

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    # Warp 1.19 keeps the CPU tile arena of every launch behind one process-wide pointer (not thread-local, see
    # warp/native/tile.h) when tiles live in stack memory: two CPU launches from different threads (run_sharded)
    # race on it and write through a pointer into the other thread's finished stack frame, which corrupted the
    # heap about once in ten runs of test_eikonal + test_env + test_examples ("malloc(): unaligned tcache chunk").
    # No kernel of this project uses tiles, so the arena is not needed.
    wp.config.enable_tiles_in_stack_memory = False
    if os.environ.get("PCNTF_WARP_DEBUG") == "1":
        # bounds-checked debug builds (an out-of-range index aborts with the failed assertion), kept in their own
        # cache so that they never replace the release builds
        wp.config.mode = "debug"
        wp.config.kernel_cache_dir = os.path.join(tempfile.gettempdir(), "pcntf-warp-debug-kernels")
    with tempfile.TemporaryFile() as captured:
        try:
            saved = os.dup(2)
        except OSError:  # no stderr to protect
            wp.init()
            return wp
        try:
            os.dup2(captured.fileno(), 2)
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        other = [line for line in captured.read().splitlines(keepends=True) if _NO_DRIVER_NOTICE not in line]
    if other:
        os.write(2, b"".join(other))
    return wp


def load_kernel_modules(*names: str, device: str = "cpu") -> None:
    """Import the Warp kernel modules ``names`` (e.g. ``"kernels.rollout"``) and load them on ``device``, compiling
    them into Warp's kernel cache if they are not there yet: what a parent process does before it starts workers
    that launch them, so that the workers only ever read finished cache entries."""
    import importlib

    wp = init_warp()
    for name in names:
        wp.load_module(importlib.import_module(name), device=device)


def parse_device(device) -> str:
    """The one device syntax of the project, shared by Warp and torch: ``"cpu"``, ``"cuda"`` (= ``"cuda:0"``),
    ``"cuda:N"`` with ``N >= 0``, or a ``torch.device``; returns the canonical name. Existence is not checked."""
    name = str(device) if device is not None else "cpu"
    if name == "cuda":
        name = "cuda:0"
    if name == "cpu":
        return name
    index = name[5:] if name.startswith("cuda:") else ""
    if not (index.isdigit() and str(int(index)) == index):
        raise ArgumentError(f"device must be 'cpu', 'cuda' or 'cuda:N' with N >= 0, got {device!r}")
    return name


def resolve_device(device) -> str:
    """Normalise a device argument (see :func:`parse_device`) to a Warp device name, raising
    :class:`ArgumentError` if the device does not exist on this machine."""
    name = parse_device(device)
    wp = init_warp()
    if name.startswith("cuda") and name not in {str(d) for d in wp.get_devices()}:
        raise ArgumentError(f"device {name!r} is not available here (Warp sees {[str(d) for d in wp.get_devices()]})")
    return name


def default_threads() -> int:
    """Threads to shard CPU launches over: ``PCNTF_THREADS`` if set, else the number of usable cores."""
    env = os.environ.get("PCNTF_THREADS")
    if env:
        n = int(env)
        if n < 1:
            raise ArgumentError(f"PCNTF_THREADS must be >= 1, got {env!r}")
        return n
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def torch_threads(threads: int):
    """Run the block with ``threads`` torch intra-op threads and restore the process's count afterwards, also on
    an error: a library call must not leave its thread count to the caller (torch's setting is process-wide)."""
    import torch

    if isinstance(threads, bool) or not isinstance(threads, numbers.Integral) or threads < 1:
        raise ArgumentError(f"torch threads must be an integer >= 1, got {threads!r}")
    previous = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def shard_ranges(n: int, shards: int) -> list[tuple[int, int]]:
    """Split ``range(n)`` into at most ``shards`` contiguous ``(start, count)`` pieces of near-equal size."""
    shards = max(1, min(shards, n))
    base, extra = divmod(n, shards)
    out, start = [], 0
    for i in range(shards):
        count = base + (1 if i < extra else 0)
        out.append((start, count))
        start += count
    return out


@lru_cache(maxsize=8)
def _pool(threads: int) -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=threads, thread_name_prefix="pcntf-warp")


def run_sharded(fn, n: int, device: str, threads: int | None = None) -> None:
    """Call ``fn(start, count)`` over shards of ``range(n)``: in parallel threads on CPU, once on CUDA.

    The kernels ``fn`` launches must already be loaded (``wp.load_module``) before this is called, since module
    loading is not thread-safe.
    """
    threads = default_threads() if threads is None else threads
    if not device.startswith("cpu") or threads <= 1 or n < 2:
        fn(0, n)
        return
    parts = shard_ranges(n, threads)
    futures = [_pool(len(parts)).submit(fn, s, c) for s, c in parts[1:]]
    try:
        fn(*parts[0])
    finally:
        # every shard finishes before anything propagates: a kernel still running in a worker writes into arrays
        # that the caller frees as soon as an exception unwinds it
        wait(futures)
    for f in futures:
        f.result()
