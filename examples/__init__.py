"""Short runnable examples of the public API (run each with ``.venv/bin/python -m examples.NAME``)."""
