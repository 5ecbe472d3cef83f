"""Internal implementation package. Public entry points live in the thin modules of :mod:`pcntf_warp`."""
