# multinmf: make demo | make test | make segment MESH=path K=5 | make install | make gallery | make timing | make bench | make evaluate | make experiments
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
MULTINMF_DATA ?= ../shared/data
export MULTINMF_DATA
OUT ?= out
MESH ?=
K ?= 5
# e.g. make bench BENCH_ARGS="--rows psb,psb42full --models 1,2 --repeats 1 --output /tmp/bench.md"
BENCH_ARGS ?=

.PHONY: install test demo segment gallery timing bench evaluate experiments clean

# The bytecode is compiled here, as a non-editable install has it: where Python may not write it
# (PYTHONDONTWRITEBYTECODE), every run would compile the package again (0.1 to 0.2 s a run).
$(BIN)/multinmf: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[test,plot]"
	$(BIN)/python -m compileall -q multinmf
	touch $@

install: $(BIN)/multinmf

test: install
	$(BIN)/python -m pytest -q

demo: install
	mkdir -p $(OUT)
	$(BIN)/multinmf generate starfish --faces 3000 -o $(OUT)/starfish.off --seg $(OUT)/starfish_truth.seg
	$(BIN)/multinmf segment $(OUT)/starfish.off -k 6 -o $(OUT)/starfish_segmented.ply \
		--seg $(OUT)/starfish.seg --json $(OUT)/starfish.json --png $(OUT)/starfish.png --html $(OUT)/starfish.html
	$(BIN)/multinmf compare $(OUT)/starfish.off $(OUT)/starfish.seg $(OUT)/starfish_truth.seg
	@echo "demo outputs in $(OUT)/: starfish.png (a picture), starfish.html (open in a browser), starfish_segmented.ply (MeshLab, Blender, ParaView), starfish.seg, starfish.json"

segment: install
	@test -n "$(MESH)" || (echo "usage: make segment MESH=path/to/mesh.off K=5" >&2; exit 2)
	mkdir -p $(OUT)
	$(BIN)/multinmf segment "$(MESH)" -k $(K) -o $(OUT)/$(basename $(notdir $(MESH)))_k$(K).ply \
		--seg $(OUT)/$(basename $(notdir $(MESH)))_k$(K).seg --json $(OUT)/$(basename $(notdir $(MESH)))_k$(K).json

gallery: install
	$(BIN)/python experiments/gallery.py

timing: install
	$(BIN)/python experiments/timing_table.py

bench: install
	$(BIN)/python experiments/bench_scaling.py $(BENCH_ARGS)

evaluate: install
	$(BIN)/multinmf evaluate --psb $(MULTINMF_DATA)/psb --method nmf --out experiments/results/evaluate_nmf
	$(BIN)/multinmf evaluate --psb $(MULTINMF_DATA)/psb --method spectral --out experiments/results/evaluate_spectral
	$(BIN)/multinmf evaluate --psb $(MULTINMF_DATA)/psb --method spectral --affinity gaussian --out experiments/results/evaluate_spectral_gaussian
	$(BIN)/multinmf evaluate --psb $(MULTINMF_DATA)/psb --method nmf -k auto --out experiments/results/evaluate_nmf_auto
	$(BIN)/multinmf evaluate --psb $(MULTINMF_DATA)/psb --method nmf -k mode --out experiments/results/evaluate_nmf_mode
	$(BIN)/multinmf evaluate --psb $(MULTINMF_DATA)/psb --method nmf --hierarchical --out experiments/results/evaluate_nmf_hierarchical
	$(BIN)/multinmf evaluate --psb $(MULTINMF_DATA)/psb --method nmf --affinity gaussian --out experiments/results/evaluate_nmf_gaussian

experiments: install
	$(BIN)/python experiments/auto_k.py
	$(BIN)/python experiments/one_k_levers.py
	$(BIN)/python experiments/multires_agreement.py
	$(BIN)/python experiments/refinement.py
	$(BIN)/python experiments/nmf_vs_spectral.py
	$(BIN)/python experiments/sparsity.py
	$(BIN)/python experiments/hierarchy.py
	$(BIN)/python experiments/solvers.py
	$(BIN)/python experiments/figures.py
	$(BIN)/python experiments/ablation.py
	$(BIN)/python experiments/large_meshes.py
	$(BIN)/python experiments/real_meshes.py
	$(BIN)/python experiments/batch_benchmark.py --repeats 2

clean:
	rm -rf $(OUT) .pytest_cache
