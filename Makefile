# Two entry points: `make demo` (set up, then run the main job on the default scene) and `make test`.
# Both create or reuse the virtual environment in .venv.
PY := .venv/bin/python
STAMP := .venv/.installed

.PHONY: setup demo test bench clean scenes constraints

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]' -c constraints.txt
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	.venv/bin/pcntf demo --out out/demo

test: $(STAMP)
	.venv/bin/ruff check .
	$(PY) -m pytest

bench: $(STAMP)
	.venv/bin/pcntf bench rollout --json
	.venv/bin/pcntf bench eikonal --json

clean:
	rm -rf out .pytest_cache

# Regenerate the committed example scenes in scenes/ (deterministic by seed).
scenes: $(STAMP)
	.venv/bin/pcntf scene generate --suite rooms --seed 0 --out scenes/rooms_0.usda --force
	.venv/bin/pcntf scene generate --suite heldout --seed 0 --out scenes/heldout_0.usda --force
	.venv/bin/pcntf scene generate --suite terrain --seed 0 --out scenes/terrain_0.usda --force
	.venv/bin/pcntf scene import-rosmap ../shared/maps/lse_arena.yaml --episodes 4 --out scenes/lse_arena.usda --force

# Re-pin constraints.txt from a fresh virtual environment of the default build.
constraints:
	rm -rf /tmp/pcntf-constraints && python3 -m venv /tmp/pcntf-constraints
	/tmp/pcntf-constraints/bin/python -m pip install --quiet --upgrade pip
	/tmp/pcntf-constraints/bin/python -m pip install --quiet -e '.[test]'
	{ head -2 constraints.txt; /tmp/pcntf-constraints/bin/python -m pip freeze | grep -v -e '^-e' -e pcntf \
	  | sed 's/^torch==\(.*\)+cpu$$/torch==\1/'; } > constraints.txt.new && mv constraints.txt.new constraints.txt
