"""Grid Eikonal solver (issue 3): internal package; the public API is :mod:`pcntf_warp.eikonal`."""
