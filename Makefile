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

.PHONY: install test reproduce bench clean-venv test-debian13 study-fiber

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

# FEM test subset on Debian 13 (dolfinx 0.9, numpy 2) in a debootstrap chroot (as root; ~3 GB).
test-debian13:
	bash scripts/debian13.sh
