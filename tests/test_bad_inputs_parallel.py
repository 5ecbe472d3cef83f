"""Bad input on the parallel options of ``pcntf data generate`` and ``pcntf eval nav`` (``--workers``,
``--ray-address``), one row per
case (see ``tests/badinput.py`` for the standard: one line naming what was wrong, a non-zero exit, nothing half
written). Grow the table with every new option of an episode-parallel command."""

from __future__ import annotations

import sys

import pytest

from badinput import SCENES, Case, run_case

GEN = ("data", "generate", "--out", "{tmp}/ds", "--quick")
NAV = ("eval", "nav", "--scene", str(SCENES / "rooms_0.usda"), "--quick", "--methods", "oracle", "--out", "{tmp}/nav")

CASES = [
    Case("workers_zero", (*GEN, "--workers", "0"), ("--workers", ">= 1"), untouched=("{tmp}/ds",)),
    Case("workers_negative", (*GEN, "--workers", "-1"), ("--workers", ">= 1"), untouched=("{tmp}/ds",)),
    Case("workers_text", (*GEN, "--workers", "two"), ("--workers", "two"), untouched=("{tmp}/ds",)),
    Case("workers_float", (*GEN, "--workers", "1.5"), ("--workers", "1.5"), untouched=("{tmp}/ds",)),
    Case("ray_address_empty", (*GEN, "--ray-address", ""), ("--ray-address", "HOST:PORT"), untouched=("{tmp}/ds",)),
    Case("nav_workers_zero", (*NAV, "--workers", "0"), ("--workers", ">= 1"), untouched=("{tmp}/nav",)),
    Case("nav_workers_text", (*NAV, "--workers", "two"), ("--workers", "two"), untouched=("{tmp}/nav",)),
    Case("nav_ray_address_blank", (*NAV, "--ray-address", " "), ("--ray-address", "HOST:PORT"),
         untouched=("{tmp}/nav",)),
]

#: Rows that need Ray installed (they reach the connection step); skipped where the extra is missing.
RAY_CASES = [
    Case("ray_unreachable", (*GEN, "--ray-address", "127.0.0.1:1"), ("--ray-address", "127.0.0.1:1", "cannot reach"),
         untouched=("{tmp}/ds",)),
    Case("ray_client_unreachable", (*GEN, "--ray-address", "ray://127.0.0.1:1"),
         ("--ray-address", "ray://127.0.0.1:1", "cannot reach"), untouched=("{tmp}/ds",)),
    Case("ray_bad_port", (*GEN, "--ray-address", "127.0.0.1:port"), ("--ray-address", "127.0.0.1:port"),
         untouched=("{tmp}/ds",)),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_gives_one_clear_line(case, tmp_path, capsys):
    run_case(case, tmp_path, capsys)


def test_ray_address_without_ray_names_the_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError, as without the extra
    case = Case("ray_missing", (*GEN, "--ray-address", "auto"), ("--ray-address", "pcntf-warp[ray]", "pip install"),
                untouched=("{tmp}/ds",))
    run_case(case, tmp_path, capsys)
    nav = Case("nav_ray_missing", (*NAV, "--ray-address", "auto"), ("--ray-address", "pcntf-warp[ray]", "pip install"),
               untouched=("{tmp}/nav",))
    run_case(nav, tmp_path, capsys)


@pytest.mark.parametrize("case", RAY_CASES, ids=[c.id for c in RAY_CASES])
def test_unreachable_ray_cluster_is_one_line_and_quick(case, tmp_path, capsys):
    import time

    pytest.importorskip("ray")
    start = time.perf_counter()
    run_case(case, tmp_path, capsys)
    assert time.perf_counter() - start < 30, "joining an unreachable cluster must give up within a bounded wait"


def test_the_table_has_no_duplicate_ids():
    ids = [c.id for c in CASES + RAY_CASES]
    assert len(ids) == len(set(ids))
