"""Every example runs and shows what its docstring promises."""

from __future__ import annotations

import numpy as np


def test_payload_braking(tmp_path, capsys):
    from examples import payload_braking

    out = payload_braking.main(str(tmp_path / "hall.usda"))
    d = np.array(out["stopping_distance_m"])
    assert np.all(np.diff(d) > 0.05) and 0.3 < d[0] < 0.6
    assert out["energy_residual_j"] < 1e-4


def test_time_field(tmp_path, capsys):
    from examples import time_field

    out = time_field.main(str(tmp_path / "T.png"))
    assert out["reached"] and out["length_m"] >= out["straight_m"]
    assert (tmp_path / "T.png").read_bytes()[:4] == b"\x89PNG"


def test_differentiable_stop(capsys):
    from examples import differentiable_stop

    out = differentiable_stop.main()
    assert abs(out["errors"][0]) > 0.3 and abs(out["errors"][-1]) < 0.01
