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

.PHONY: setup quickstart quickstart-rows test test-fast lint format clean world-cpu world-study world-rows world-rows-paper plan-env
setup: $(VENV)/.installed

$(VENV)/.installed: setup.py constraints.txt scripts/system_deps.sh
	bash scripts/system_deps.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	touch $@

# The main job on the embedded default (synthetic data, CPU), stage by stage in $(WORKDIR).
# Each stage resumes or skips what the workdir already holds, so a second run is quick.
# Psi is the scaling study's model (experiments/configs/quickstart.py: world_cpu `s` at a
# quickstart budget); tokenizers use FSQ levels (8,5,5,5) (codebook 1000) to match it.
QS_CFG = experiments/configs/quickstart.py
QS_FAMILIES = procedural,collision,procedural,drop,procedural,agents,procedural,deformable
HLQ_QUICK = --config.data.clips_dir=$(WORKDIR)/clips "--config.model.levels=(8,5,5,5)" \
	--config.train.steps=600
CODECS = rgb=$(WORKDIR)/hlq_rgb/codec depth=$(WORKDIR)/hlq_depth/codec flow=$(WORKDIR)/hlq_flow/codec
QS_STORES = --config.data.store=$(WORKDIR)/store --config.heldout.store=$(WORKDIR)/heldout_store
QS_RUN = --workdir $(WORKDIR)/psi --config.pretrain.data.store=$(WORKDIR)/store \
	--config.pretrain.heldout.store=$(WORKDIR)/heldout_store $(foreach c,$(CODECS),--config.codecs.$(c))
QS_P3SIM = --predictor p3sim --config.p3sim_workdir=$(WORKDIR)/psi --config.p3sim_config=$(QS_CFG):rollout \
	--config.p3sim_sampling=greedy $(foreach c,$(CODECS),--config.p3sim_codecs.$(c))

# Clips -> token store in two processes (shards 0/2 and 1/2; the last to finish writes the
# index): the stores hold Gamma's per-pair RGB renders (data.rgb_evidence), which dominate.
QS_PREPROCESS = $(PY) -m experiments.preprocess --config $(QS_CFG) --clips $(WORKDIR)/$(1) --out $(WORKDIR)/$(2) \
	$(foreach c,$(CODECS),--codec $(c)) --shard 0/2 $(3) & pid=$$!; \
	$(PY) -m experiments.preprocess --config $(QS_CFG) --clips $(WORKDIR)/$(1) --out $(WORKDIR)/$(2) \
	$(foreach c,$(CODECS),--codec $(c)) --shard 1/2 $(3) && wait $$pid

quickstart: setup
	$(PY) -m experiments.make_synthetic --out $(WORKDIR)/clips --clips 240 --workers 0 --contact-sheet $(WORKDIR)/contact_sheet.png \
		--families $(QS_FAMILIES)
	$(PY) -m experiments.make_synthetic --out $(WORKDIR)/heldout_clips --clips 16 --seed 5000000 --families $(QS_FAMILIES)
	$(PY) -m experiments.geometry_demo --out $(WORKDIR)/geometry_demo.png
	$(MAKE) --no-print-directory $(foreach m,rgb depth flow,$(WORKDIR)/hlq_$(m)/summary.json)
	$(call QS_PREPROCESS,heldout_clips,heldout_store,)
	$(call QS_PREPROCESS,clips,store,--sequence-figure $(WORKDIR)/sequences.png)
	$(PY) -m experiments.pretrain --config $(QS_CFG) --workdir $(WORKDIR)/psi --cpu_devices=1 $(QS_STORES)
	$(PY) -m experiments.rollout --config $(QS_CFG):rollout $(QS_RUN) --out $(WORKDIR)/rollout \
		--config.rollout.steps=3 --config.simulator.greedy=True
	$(PY) -m experiments.simulate --config $(QS_CFG):simulate --task collision $(QS_RUN) --out $(WORKDIR)/simulate_collision
	$(foreach p,copy_source warp_bgfill,$(PY) -m experiments.evaluate --benchmark synthetic --data $(WORKDIR)/eval_data \
		--config.synthetic.clips_per_case=2 --predictor $(p) --out $(WORKDIR)/eval_$(p) &&) true
	$(PY) -m experiments.evaluate --benchmark synthetic --data $(WORKDIR)/eval_data \
		--config.synthetic.clips_per_case=2 $(QS_P3SIM) --out $(WORKDIR)/eval_p3sim

# The target-RGB rows of docs/results.md §2 on the quickstart's benchmark
# plus its partial-dynamics cases (collision, deformable): a second Psi trained on the paper's
# data (no rendered RGB evidence in its sequences), the references, the RGB codec's ceiling,
# each (evidence, composite) setting and the table with a picture (rgb_rows/).
QS_ROWS_EVAL = $(PY) -m experiments.evaluate --benchmark synthetic --data $(WORKDIR)/eval_data \
	--config.synthetic.clips_per_case=2 --config.synthetic.partial_cases=collision,deformable
QS_ROW = $(QS_ROWS_EVAL) --predictor p3sim --config.p3sim_config=$(QS_CFG):rollout \
	--config.p3sim_sampling=greedy $(foreach c,$(CODECS),--config.p3sim_codecs.$(c))
# name:Psi:rgb_evidence:composite:rgb_readout:carry_unknown:composite_fallback; `best` is the configs' default.
QS_ROWS = paper:psi_paper:none:none:sample:false:none evidence_only:psi_paper:geometry:none:sample:false:none \
	evidence_training:psi:geometry:none:sample:false:none composite_only:psi_paper:none:covisible:sample:false:none \
	full:psi:geometry:covisible:sample:false:none composite_only_best:psi_paper:none:observed:mean:true:splat \
	best:psi:geometry:observed:mean:true:splat
row = $(word $(1),$(subst :, ,$(2)))
# The paper's data for psi_paper: image-flow tokens and no rendered evidence, in stores of its own.
PAPER_DATA = --config.data.flow_reference=image --config.data.rgb_evidence=False
quickstart-rows: quickstart
	$(call QS_PREPROCESS,heldout_clips,heldout_store_paper,$(PAPER_DATA))
	$(call QS_PREPROCESS,clips,store_paper,$(PAPER_DATA))
	$(PY) -m experiments.pretrain --config $(QS_CFG) --workdir $(WORKDIR)/psi_paper --cpu_devices=1 \
		--config.data.store=$(WORKDIR)/store_paper --config.heldout.store=$(WORKDIR)/heldout_store_paper $(PAPER_DATA)
	$(foreach p,copy_source warp_bgfill,$(QS_ROWS_EVAL) --predictor $(p) --out $(WORKDIR)/rows/$(p) &&) true
	test -f $(WORKDIR)/rows/codec_ceiling/aggregate.json || ( \
		$(PY) -m experiments.bench.codec_ceiling --codec $(WORKDIR)/hlq_rgb/codec --clips $(WORKDIR)/heldout_clips \
			--benchmark_data $(WORKDIR)/eval_data --benchmark_out $(WORKDIR)/rows/codec_ceiling_predictions && \
		$(QS_ROWS_EVAL) --predictions $(WORKDIR)/rows/codec_ceiling_predictions --out $(WORKDIR)/rows/codec_ceiling )
	$(foreach r,$(QS_ROWS),$(QS_ROW) --config.p3sim_workdir=$(WORKDIR)/$(call row,2,$(r)) \
		--config.p3sim_rgb_evidence=$(call row,3,$(r)) --config.p3sim_composite=$(call row,4,$(r)) \
		--config.p3sim_rgb_readout=$(call row,5,$(r)) --config.p3sim_carry_unknown=$(call row,6,$(r)) \
		--config.p3sim_composite_fallback=$(call row,7,$(r)) --out $(WORKDIR)/rows/$(call row,1,$(r)) &&) true
	$(PY) -m experiments.rgb_rows $(foreach r,$(QS_ROWS),--row $(call row,1,$(r))=$(WORKDIR)/rows/$(call row,1,$(r))) \
		$(foreach p,copy_source warp_bgfill codec_ceiling,--ref $(p)=$(WORKDIR)/rows/$(p)) --out $(WORKDIR)/rgb_rows
	$(PY) -m experiments.bench.disoccluded_bands --data $(WORKDIR)/eval_data \
		$(foreach r,best composite_only_best warp_bgfill copy_source,--run $(r)=$(WORKDIR)/rows/$(r)) --out $(WORKDIR)/rgb_rows

# The reference recipe (docs/results.md §3): 2,400 synthetic clips, codecs,
# token stores with flow over 1-7 frames, Psi (experiments/configs/world_cpu.py, SIZE=s),
# then the held-out benchmark and the diagnostics. Every stage resumes or skips what exists.
WORLD ?= runs/world
SIZE ?= s
WORLD_CODECS = rgb=$(WORLD)/hlq_rgb/codec depth=$(WORLD)/hlq_depth/codec flow=$(WORLD)/hlq_flow/codec
WORLD_CFG = experiments/configs/world_cpu.py
# Every checkpoint is kept (15 x 18 MB for `s`): the budget curve branches from steps 300 and 600 (docs/results.md §3.2).
world-cpu: setup $(WORLD)/store/index.json $(WORLD)/heldout_store/index.json
	$(PY) -m experiments.pretrain --config $(WORLD_CFG):$(SIZE) --workdir $(WORLD)/psi_$(SIZE) --cpu_devices=1 \
		--config.data.store=$(WORLD)/store --config.heldout.store=$(WORLD)/heldout_store --config.checkpoint.keep=20
	$(MAKE) --no-print-directory world-eval WORLD_RUN=$(WORLD)/psi_$(SIZE)

# The scaling study (sizes s, m, l x 3 FLOP budgets) on the same stores.
world-study: setup $(WORLD)/store/index.json $(WORLD)/heldout_store/index.json
	$(PY) -m experiments.scaling --workdir $(WORLD)/study \
		--override=data.store=$(WORLD)/store --override=heldout.store=$(WORLD)/heldout_store

# The benchmark (24 items, 128 px) for WORLD_RUN: the references once per WORLD (copy_source,
# warp_bgfill, the RGB codec's ceiling), then p3sim sampled greedily (the best setting for
# the small model; docs/results.md §3.4), the teacher-forced diagnostics and the table of issue #13's targets.
WORLD_DIAG_CODECS = $(foreach c,$(WORLD_CODECS),--config.codecs.$(c))
world-eval:
	$(foreach p,copy_source warp_bgfill,$(PY) -m experiments.evaluate --benchmark synthetic --data $(WORLD)/eval_data \
		--predictor $(p) --out $(WORLD)/eval_$(p) &&) true
	test -f $(WORLD)/eval_codec_ceiling/aggregate.json || ( \
		$(PY) -m experiments.bench.codec_ceiling --codec $(WORLD)/hlq_rgb/codec --clips $(WORLD)/heldout_clips \
			--benchmark_data $(WORLD)/eval_data --benchmark_out $(WORLD)/codec_ceiling_predictions && \
		$(PY) -m experiments.evaluate --benchmark synthetic --data $(WORLD)/eval_data \
			--predictions $(WORLD)/codec_ceiling_predictions --out $(WORLD)/eval_codec_ceiling )
	$(PY) -m experiments.evaluate --benchmark synthetic --data $(WORLD)/eval_data \
		--predictor p3sim --config.p3sim_workdir=$(WORLD_RUN) \
		--config.p3sim_config=experiments/configs/rollout_world.py:$(SIZE) --config.p3sim_sampling=greedy \
		$(foreach c,$(WORLD_CODECS),--config.p3sim_codecs.$(c)) --out $(WORLD_RUN)/eval_p3sim_greedy
	$(PY) -m experiments.diagnose --config.workdir=$(WORLD_RUN) --config.clips=$(WORLD)/eval_data --config.simulator.rgb_evidence=geometry \
		$(WORLD_DIAG_CODECS) --config.out=$(WORLD_RUN)/diagnose
	$(PY) -m experiments.world_targets --run $(WORLD_RUN) --refs $(WORLD) --out $(WORLD_RUN)/targets

# The target-RGB rows of docs/results.md §2 at the recipe's budget, on its benchmark (24 items) plus the
# partial-dynamics cases (16 items): the settings of QS_ROWS that use the recipe's Psi (trained with the
# rendered evidence); `make world-rows-paper` builds stores of the paper's data (image-flow tokens, no
# renders: PAPER_DATA), trains the second Psi on them (1,500
# steps: 65-110 minutes here, by load) and scores the four rows that use it (~6 minutes).
# copy_source, warp_bgfill and the RGB codec's ceiling are scored on the same 40 items.
WORLD_ROWS_EVAL = $(PY) -m experiments.evaluate --benchmark synthetic --data $(WORLD)/eval_data \
	--config.synthetic.partial_cases=collision,deformable \
	--config.p3sim_config=experiments/configs/rollout_world.py:$(SIZE) --config.p3sim_sampling=greedy \
	$(foreach c,$(WORLD_CODECS),--config.p3sim_codecs.$(c))
WORLD_ROW = $(WORLD_ROWS_EVAL) --predictor p3sim --config.p3sim_workdir=$(WORLD)/$(call row,2,$(1)) \
	--config.p3sim_rgb_evidence=$(call row,3,$(1)) --config.p3sim_composite=$(call row,4,$(1)) \
	--config.p3sim_rgb_readout=$(call row,5,$(1)) --config.p3sim_carry_unknown=$(call row,6,$(1)) \
	--config.p3sim_composite_fallback=$(call row,7,$(1)) --out $(WORLD)/rows/$(call row,1,$(1))
world-rows: setup
	$(foreach p,copy_source warp_bgfill,$(WORLD_ROWS_EVAL) --predictor $(p) --out $(WORLD)/rows/$(p) &&) true
	test -f $(WORLD)/rows/codec_ceiling/aggregate.json || ( \
		$(PY) -m experiments.bench.codec_ceiling --codec $(WORLD)/hlq_rgb/codec --clips $(WORLD)/heldout_clips \
			--benchmark_data $(WORLD)/eval_data --benchmark_out $(WORLD)/rows/codec_ceiling_predictions && \
		$(WORLD_ROWS_EVAL) --predictions $(WORLD)/rows/codec_ceiling_predictions --out $(WORLD)/rows/codec_ceiling )
	$(foreach r,$(foreach x,$(QS_ROWS),$(if $(findstring :psi_paper:,$(x)),,$(x))),\
		$(call WORLD_ROW,$(subst :psi:,:psi_$(SIZE):,$(r))) &&) true
WORLD_PREPROCESS = $(PY) -m experiments.preprocess --config $(WORLD_CFG) --clips $(WORLD)/$(1) --out $(WORLD)/$(2) \
	$(foreach c,$(WORLD_CODECS),--codec $(c)) --shard 0/2 $(3) & pid=$$!; \
	$(PY) -m experiments.preprocess --config $(WORLD_CFG) --clips $(WORLD)/$(1) --out $(WORLD)/$(2) \
	$(foreach c,$(WORLD_CODECS),--codec $(c)) --shard 1/2 $(3) && wait $$pid
world-rows-paper: setup
	$(call WORLD_PREPROCESS,heldout_clips,heldout_store_paper,$(PAPER_DATA))
	$(call WORLD_PREPROCESS,clips,store_paper,$(PAPER_DATA))
	$(PY) -m experiments.pretrain --config $(WORLD_CFG):$(SIZE) --workdir $(WORLD)/psi_$(SIZE)_paper --cpu_devices=1 \
		--config.data.store=$(WORLD)/store_paper --config.heldout.store=$(WORLD)/heldout_store_paper $(PAPER_DATA)
	$(foreach r,$(foreach x,$(QS_ROWS),$(if $(findstring :psi_paper:,$(x)),$(x))),\
		$(call WORLD_ROW,$(subst :psi_paper:,:psi_$(SIZE)_paper:,$(r))) &&) true

$(WORLD)/clips/.done:
	$(PY) -m experiments.make_synthetic --out $(WORLD)/clips --clips 2400 --seed 0 --workers 0 --contact-sheet $(WORLD)/contact_sheet.png
	touch $@
$(WORLD)/heldout_clips/.done:
	$(PY) -m experiments.make_synthetic --out $(WORLD)/heldout_clips --clips 64 --seed 5000000
	touch $@
# Codecs on a seeded subset of the training clips; the flow codec also sees flow over 2-7 frames.
# Fixed step counts (no wall-time budget): the same clips give the same codecs whatever the load.
$(WORLD)/hlq_rgb/summary.json: $(WORLD)/clips/.done
	$(PY) -m experiments.train_tokenizer --config experiments/configs/hlq_rgb.py --config.workdir=$(WORLD)/hlq_rgb \
		--config.data.clips_dir=$(WORLD)/clips --config.data.max_clips=300 "--config.model.levels=(8,5,5,5)" \
		--config.train.steps=1200
$(WORLD)/hlq_depth/summary.json: $(WORLD)/clips/.done
	$(PY) -m experiments.train_tokenizer --config experiments/configs/hlq_depth.py:quick --config.workdir=$(WORLD)/hlq_depth \
		--config.data.clips_dir=$(WORLD)/clips --config.data.max_clips=200 "--config.model.levels=(8,5,5,5)" \
		--config.train.steps=800
$(WORLD)/hlq_flow/summary.json: $(WORLD)/clips/.done
	$(PY) -m experiments.train_tokenizer --config experiments/configs/hlq_flow.py:quick --config.workdir=$(WORLD)/hlq_flow \
		--config.data.clips_dir=$(WORLD)/clips --config.data.max_clips=150 --config.data.flow_gaps=7 \
		"--config.model.levels=(8,5,5,5)" --config.train.steps=800
$(WORLD)/%/index.json: $(WORLD)/hlq_rgb/summary.json $(WORLD)/hlq_depth/summary.json $(WORLD)/hlq_flow/summary.json \
		$(WORLD)/clips/.done $(WORLD)/heldout_clips/.done
	$(foreach i,0 1,$(PY) -m experiments.preprocess --config $(WORLD_CFG) --shard $(i)/2 \
		--clips $(WORLD)/$(if $(filter heldout_store,$*),heldout_clips,clips) \
		--out $(WORLD)/$* $(foreach c,$(WORLD_CODECS),--codec $(c)) $(if $(filter 0,$(i)),& pid=$$!;,&& wait $$pid))

# Small HLQ tokenizers on the quickstart clips (reused once trained: summary.json is written last);
# the flow codec also sees flow over 2-7 frames (the store holds them: quickstart.py's data.flow_gaps).
# The RGB codec's LPIPS term makes a step 1.9x as long, so it runs 300 steps in the time of 600.
$(WORKDIR)/hlq_%/summary.json:
	$(PY) -m experiments.train_tokenizer --config experiments/configs/hlq_$*.py:quick \
		--config.workdir=$(WORKDIR)/hlq_$* $(HLQ_QUICK) $(if $(filter flow,$*),--config.data.flow_gaps=7) \
		$(if $(filter rgb,$*),--config.train.steps=300)

# The TPU plan (experiments.plan) needs libtpu, which must not share the CPU environment:
# with libtpu installed, jax's profiler loads libtpu's plugin (a segfault in CPU profiles) and
# libtpu leaves a lockfile in the temp directory that later CPU runs trip over.
PLAN_VENV ?= .venv-plan
plan-env: $(PLAN_VENV)/.installed
$(PLAN_VENV)/.installed: setup.py constraints.txt
	test -x $(PLAN_VENV)/bin/python || $(PYTHON) -m venv $(PLAN_VENV)
	$(PLAN_VENV)/bin/python -m pip install -q --upgrade pip
	$(PLAN_VENV)/bin/python -m pip install -q -c constraints.txt -e '.[plan]'
	touch $@

# House style (pyproject.toml): `make format` applies it, `make lint` fails on drift.
lint: setup
	$(VENV)/bin/ruff format --check --diff .
	$(VENV)/bin/ruff check .

format: setup
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

test: lint
	$(PY) -m pytest -q tests

# The tests without the end-to-end ones (marker `slow`, pyproject.toml): for the edit-test loop.
test-fast: lint
	$(PY) -m pytest -q -m "not slow" tests

clean:
	rm -rf $(VENV) runs
