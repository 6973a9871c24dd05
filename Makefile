# Two entry points for a newcomer (see README): `make quickstart` and `make test`.
# Both set up first; the set-up is stamped, so a second run only re-installs when
# setup.py or constraints.txt changed.
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
WORKDIR ?= runs/quickstart
# OSMesa is the default headless OpenGL backend (faster than EGL on llvmpipe here);
# override with `make quickstart PYOPENGL_PLATFORM=egl`.
export PYOPENGL_PLATFORM ?= osmesa

.PHONY: setup quickstart test clean
setup: $(VENV)/.installed

$(VENV)/.installed: setup.py constraints.txt scripts/system_deps.sh
	bash scripts/system_deps.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	touch $@

# The main job on the embedded default (synthetic data, CPU).
# Each stage skips what its workdir already holds, so a second run is quick.
quickstart: setup
	$(PY) -m experiments.make_synthetic --out $(WORKDIR)/clips --clips 16 --contact-sheet $(WORKDIR)/contact_sheet.png
	$(PY) -m experiments.geometry_demo --out $(WORKDIR)/geometry_demo.png
	$(PY) -m experiments.preprocess --clips $(WORKDIR)/clips --out $(WORKDIR)/store --sequence-figure $(WORKDIR)/sequences.png
	$(PY) -m experiments.evaluate --benchmark synthetic --data $(WORKDIR)/eval_data --predictor warp_bgfill --out $(WORKDIR)/eval_warp_bgfill

test: setup
	$(PY) -m pytest -q tests

clean:
	rm -rf $(VENV) runs
