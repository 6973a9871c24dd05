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

.PHONY: setup quickstart test lint format clean
setup: $(VENV)/.installed

$(VENV)/.installed: setup.py constraints.txt scripts/system_deps.sh
	bash scripts/system_deps.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	touch $@

# The main job on the embedded default (synthetic data, CPU).
# The main job, stage by stage in $(WORKDIR). Each stage resumes or skips what the workdir
# already holds, so a second run is quick. Tokenizers use FSQ levels (8,5,5,5) (codebook
# 1000) to match the tiny model's vocabulary (experiments/configs/tiny.py).
HLQ_QUICK = --config.data.clips_dir=$(WORKDIR)/clips "--config.model.levels=(8,5,5,5)" \
	--config.train.steps=600 --config.train.max_minutes=3
CODECS = rgb=$(WORKDIR)/hlq_rgb/codec depth=$(WORKDIR)/hlq_depth/codec flow=$(WORKDIR)/hlq_flow/codec

quickstart: setup
	$(PY) -m experiments.make_synthetic --out $(WORKDIR)/clips --clips 16 --contact-sheet $(WORKDIR)/contact_sheet.png
	$(PY) -m experiments.geometry_demo --out $(WORKDIR)/geometry_demo.png
	$(MAKE) --no-print-directory $(foreach m,rgb depth flow,$(WORKDIR)/hlq_$(m)/summary.json)
	$(PY) -m experiments.preprocess --clips $(WORKDIR)/clips --out $(WORKDIR)/store \
		$(foreach c,$(CODECS),--codec $(c)) --sequence-figure $(WORKDIR)/sequences.png
	$(PY) -m experiments.pretrain --config experiments/configs/tiny.py --workdir $(WORKDIR)/tiny \
		--config.data.store=$(WORKDIR)/store
	$(PY) -m experiments.rollout --config experiments/configs/rollout.py --workdir $(WORKDIR)/tiny \
		--out $(WORKDIR)/rollout --config.rollout.steps=3 \
		$(foreach c,$(CODECS),--config.codecs.$(c))
	$(PY) -m experiments.evaluate --benchmark synthetic --data $(WORKDIR)/eval_data \
		--predictor warp_bgfill --out $(WORKDIR)/eval_warp_bgfill
	$(PY) -m experiments.evaluate --benchmark synthetic --data $(WORKDIR)/eval_data \
		--predictor p3sim --config.p3sim_workdir=$(WORKDIR)/tiny --config.limit=6 \
		$(foreach c,$(CODECS),--config.p3sim_codecs.$(c)) --out $(WORKDIR)/eval_p3sim

# Small HLQ tokenizers on the quickstart clips (reused once trained: summary.json is written last).
$(WORKDIR)/hlq_%/summary.json:
	$(PY) -m experiments.train_tokenizer --config experiments/configs/hlq_$*.py:quick \
		--config.workdir=$(WORKDIR)/hlq_$* $(HLQ_QUICK)

# House style (pyproject.toml): `make format` applies it, `make lint` fails on drift.
lint: setup
	$(VENV)/bin/ruff format --check --diff .
	$(VENV)/bin/ruff check .

format: setup
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

test: lint
	$(PY) -m pytest -q tests

clean:
	rm -rf $(VENV) runs
