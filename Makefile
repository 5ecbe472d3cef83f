# Two entry points: `make demo` (set up, then run the main job on the default scene) and `make test`.
# Both create or reuse the virtual environment in .venv.
PY := .venv/bin/python
STAMP := .venv/.installed

.PHONY: setup demo test bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	.venv/bin/pcntf demo --out out/demo

test: $(STAMP)
	$(PY) -m pytest

bench: $(STAMP)
	.venv/bin/pcntf bench rollout --json
	.venv/bin/pcntf bench eikonal --json

clean:
	rm -rf out .pytest_cache
