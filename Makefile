# Two commands set everything up on a fresh Debian 12 machine (as root):
#   make test       install what is missing, then run the test suite
#   make reproduce  install what is missing, then run every study
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
DEB_PACKAGES := python3-dolfinx python3-gmsh python3-meshio python3-scipy python3-pandas \
  python3-matplotlib python3-pytest python3-venv python3-tqdm libopenblas0-pthread \
  python3-mpmath python3-skimage python3-markdown python3-wheel
STAMP := $(VENV)/.installed

.PHONY: install test reproduce bench clean-venv test-fresh test-debian12 test-debian13 study-fiber

install: $(STAMP)

$(STAMP): pyproject.toml scripts/install.sh Makefile
	bash scripts/install.sh "$(VENV)" $(DEB_PACKAGES)
	touch $(STAMP)

test: install
	$(PY) -m pytest -q $(PYTEST_ARGS)

reproduce: install
	$(PY) -m studies.reproduce $(if $(QUICK),--quick,)

study-fiber: install
	$(PY) -m studies.fiber_fitting $(ARGS)

study-%: install
	$(PY) -m studies.$(subst -,_,$*) $(ARGS)

bench: install
	$(PY) -m studies.reproduce --bench

clean-venv:
	rm -rf $(VENV)

# `make test` from a clean clone of the committed HEAD in a fresh minimal Debian root (as root;
# debootstrap, ~3 GB per release in /var/tmp/mfbench-RELEASE): RELEASE=bookworm|trixie.
# FRESH_ARGS adds options of scripts/fresh_debian.sh: --reproduce [--quick], --ref REF, --reuse.
test-fresh:
	@test -n "$(RELEASE)" || { echo "usage: make test-fresh RELEASE=bookworm|trixie" >&2; exit 2; }
	bash scripts/fresh_debian.sh $(FRESH_ARGS) $(RELEASE)

test-debian12:
	bash scripts/fresh_debian.sh $(FRESH_ARGS) bookworm

test-debian13:
	bash scripts/fresh_debian.sh $(FRESH_ARGS) trixie
