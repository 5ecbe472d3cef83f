"""Timing and memory helpers shared by the benchmarks."""

from __future__ import annotations

import statistics
import time
from pathlib import Path


def time_call(fn, repeats: int = 5, warmup: int = 1, min_seconds: float = 0.0) -> dict:
    """Median, best and all wall-clock times [s] of ``fn()`` over ``repeats`` runs after ``warmup`` runs; with
    ``min_seconds``, each sample loops ``fn`` until that long has passed and reports the per-call time."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        n, t0 = 0, time.perf_counter()
        while True:
            fn()
            n += 1
            elapsed = time.perf_counter() - t0
            if elapsed >= min_seconds:
                break
        samples.append(elapsed / n)
    return {"median_s": statistics.median(samples), "best_s": min(samples), "samples_s": samples}


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


def peak_memory_mb(fn) -> float:
    """Peak resident memory [MB] that ``fn()`` adds above the current resident set (Linux; 0 elsewhere)."""
    if not Path("/proc/self/clear_refs").exists():
        fn()
        return 0.0
    base = _status_kb("VmRSS")
    try:
        Path("/proc/self/clear_refs").write_text("5")  # reset the high-water mark
    except OSError:
        fn()
        return 0.0
    fn()
    return max(0.0, (_status_kb("VmHWM") - base) / 1024.0)
