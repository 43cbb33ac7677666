# Set-up and the two everyday commands. Everything installs into .venv; nothing else is needed.
#   make demo   - install, then run the end-to-end demo on a synthetic drive it renders itself
#   make test   - install (with the dev tools), then run the test suite (what CI runs: minutes)
#   make test-learning - the learning tier: short trainings on real frames (about 23 minutes on 2 cores)

PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# The CPU build of PyTorch; a plain "torch" requirement can pull a CUDA build of several GB.
TORCH ?= torch==2.13.0
STAMP := $(VENV)/.installed

# A headless Chromium for the test of the offline /docs page (Debian's package; needs apt-get as root or sudo).
BROWSER ?= chromium-headless-shell

.PHONY: demo test test-learning lint install browser clean image image-run

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "$(TORCH)"
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

browser:
	@command -v $(BROWSER) >/dev/null || command -v chromium >/dev/null || { \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $(BROWSER); }

demo: $(STAMP)
	$(BIN)/lidartouch demo

# pytest exits 5 when it collects no tests: that is a failure too.
test: $(STAMP) browser
	$(BIN)/python -m pytest -q; rc=$$?; if [ $$rc -eq 5 ]; then echo "pytest collected no tests" >&2; exit 1; fi; exit $$rc

# The trainings that show learning works on real frames (pytest marker "learning"; not in CI).
test-learning: $(STAMP)
	$(BIN)/python -m pytest -q -m learning; rc=$$?; if [ $$rc -eq 5 ]; then echo "pytest collected no tests" >&2; exit 1; fi; exit $$rc

# The service image, with podman or docker (see container/build.sh: BASE=..., IMAGE=...).
image:
	container/build.sh

# Run it: DATA=drives folder, CHECKPOINT=model.pt, LIDARTOUCH_API_KEYS=... (see container/run.sh).
image-run:
	container/run.sh

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) lidartouch-demo .pytest_cache
