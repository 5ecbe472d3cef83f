"""Where the command line keeps the default and the quick world-model dataset (light: read at parser build)."""

DEFAULT_DATA = "data/wm"
QUICK_DATA = "data/wm_quick"
