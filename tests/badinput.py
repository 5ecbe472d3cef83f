"""The bad-input standard, as one assertion shared by the table-driven tests (``test_bad_inputs_*.py``).

A bad input must end in exactly one line on stderr naming what was wrong (the file, prim, attribute or argument),
a non-zero exit, no traceback, and nothing half written: the outputs named by the case do not exist afterwards
(or are unchanged, for outputs that existed before), and no temporary file is left beside them.

Each table row is a :class:`Case`; ``argv`` and the output paths may use ``{tmp}`` (the test's temporary folder),
``{scenes}`` (the committed example scenes) and ``{fixtures}`` (files a row's ``setup`` made).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

SCENES = Path(__file__).resolve().parents[1] / "scenes"


@dataclass(frozen=True)
class Case:
    id: str
    argv: tuple[str, ...]
    names: tuple[str, ...]  # substrings the one error line must contain
    code: int = 2
    untouched: tuple[str, ...] = ()  # outputs that must not be created, or must keep their bytes if they existed
    setup: Callable[[Path], None] | None = field(default=None, compare=False)  # makes {tmp}/fixtures/...

    def expand(self, text: str, tmp: Path) -> str:
        return text.format(tmp=tmp, scenes=SCENES, fixtures=tmp / "fixtures")


def _fingerprint(path: Path):
    if not path.exists():
        return None
    if path.is_dir():
        return sorted((str(p.relative_to(path)), hashlib.sha1(p.read_bytes()).hexdigest() if p.is_file() else "")
                      for p in path.rglob("*"))
    return hashlib.sha1(path.read_bytes()).hexdigest()


def run_case(case: Case, tmp: Path, capsys) -> str:
    """Run ``case`` through ``pcntf``'s ``main`` and check the standard; return the error line."""
    from pcntf_warp.cli import main

    (tmp / "fixtures").mkdir(parents=True, exist_ok=True)
    if case.setup is not None:
        case.setup(tmp / "fixtures")
    capsys.readouterr()
    watched = [Path(case.expand(p, tmp)) for p in case.untouched]
    before = [_fingerprint(p) for p in watched]
    argv = [case.expand(a, tmp) for a in case.argv]
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse rejects an argument by exiting 2
        code = exc.code
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip() and not line.startswith("usage:")
             and not line.startswith("  ")]
    assert code == case.code, f"{case.id}: exit {code}, expected {case.code}; stderr:\n{err}"
    assert "Traceback" not in err, f"{case.id}: traceback on stderr:\n{err}"
    assert len(lines) == 1, f"{case.id}: expected one error line, got:\n{err}"
    for name in case.names:
        assert case.expand(name, tmp) in lines[0], f"{case.id}: {name!r} not named in {lines[0]!r}"
    for path, fp in zip(watched, before):
        assert _fingerprint(path) == fp, f"{case.id}: {path} was written"
        stale = list(path.parent.glob(f".{path.name}.*")) if path.parent.exists() else []
        assert not stale, f"{case.id}: temporaries left beside {path}: {stale}"
    return lines[0]


def untrained_elwm(fixtures: Path) -> None:
    """A ``setup``: an untrained default ELWM at ``{fixtures}/elwm`` (a loadable checkpoint of the right kind)."""
    from pcntf_warp.wm import build_model, save_checkpoint

    save_checkpoint(fixtures / "elwm" / "checkpoint.pt", build_model("elwm"))


def elwm_and_wrong_decoders(fixtures: Path) -> None:
    """A ``setup``: :func:`untrained_elwm` plus ``{fixtures}/phys/elwm_physics.pt`` sized for another model
    (contexts of 5, latents of 7)."""
    from pcntf_warp.wm import PhysicsDecoderConfig, PhysicsDecoders, save_physics_decoders

    untrained_elwm(fixtures)
    wrong = PhysicsDecoders(5, 7, 7, 1.0, PhysicsDecoderConfig(speed_head="mlp"))
    save_physics_decoders(fixtures / "phys" / "elwm_physics.pt", wrong, "elsewhere")
