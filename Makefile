# Two entry points on a fresh machine: `make demo` (install, then run the main job on the simulated
# cell) and `make test` (install, then lint and run the test suite). Both install into ./.venv.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench install clean browser

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# The CPU build of torch on these machines; a bare `torch` requirement would pull a CUDA build.
	$(BIN)/python -m pip install --quiet "torch==2.13.0"
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(BIN)/cell run --sim --target cup --trials 10

# The viewer test (tests/cell/test_review.py) drives Debian's chromium with playwright; without the browser
# (no apt-get, not root, no network) it skips rather than failing the run.
browser:
	@command -v chromium >/dev/null || ! command -v apt-get >/dev/null || \
		{ apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } || \
		echo "chromium could not be installed: the browser test will skip"

test: $(STAMP) browser
	$(BIN)/ruff check .
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python tests/bench/bench_motion.py

clean:
	rm -rf $(VENV) build *.egg-info
