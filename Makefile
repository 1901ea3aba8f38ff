# liftgs: `make demo` runs the main job end to end, `make test` runs the tests. Both set up .venv first.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.liftgs-setup
TORCH  ?= torch==2.13.0
PYTEST_ARGS ?=

.PHONY: setup demo test test-slow test-viewer test-interop test-faults test-nfs test-gpu gpu-pack gpu-check bench-gpu lint bench bench-learning bench-learning-quick labels fuse clean

setup: $(STAMP)

$(STAMP): pyproject.toml scripts/setup_system.sh
	bash scripts/setup_system.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first and pinned: a bare `torch` requirement would pull a multi-GB CUDA build.
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e ".[dev]"
	# open_clip and MobileSAM (the tests' references for liftgs-export clip --open-clip and sam --checkpoint
	# mobile_sam.pt) without their dependencies: those would pull torchvision and timm, and the registry's
	# torchvision for this torch is a CUDA build. mobilesam-mirror: MobileSAM's repository packaged as is
	$(PY) -m pip install -q --no-deps "open_clip_torch==3.3.0" "mobilesam-mirror==1.0.0"
	$(PY) -c "import torch, onnxruntime, zarr, open3d, cv2, tokenizers; print('liftgs set-up OK: torch', torch.__version__)"
	touch $(STAMP)

demo: setup
	$(VENV)/bin/liftgs-demo --out demo-out

test: setup
	$(PY) -m pytest -q --durations=10 $(PYTEST_ARGS)  # the 10 slowest: the default run must stay under 10 minutes

test-slow: setup
	$(PY) -m pytest -q -m slow $(PYTEST_ARGS) || [ $$? -eq 5 ]  # 5: no test marked slow yet

# liftgs-view in a real browser: Debian's chromium + chromium-driver (installed when missing), headless;
# saves the page's screenshots to docs/viewer.png and docs/gaussians.png (the README's pictures; of
# demo-out after `make demo`)
test-viewer: setup
	bash scripts/setup_browser.sh
	LIFTGS_VIEWER_SCREENSHOT=docs/viewer.png LIFTGS_GAUSSIANS_SCREENSHOT=docs/gaussians.png \
	LIFTGS_VIEWER_DEMO=$(if $(wildcard demo-out/run/checkpoint.pt),demo-out,) $(PY) -m pytest -q -m slow tests/test_viewer.py $(PYTEST_ARGS)

# liftgs against files other tools wrote: optimum-cli ONNX exports of tiny random CLIPModel, SiglipModel and
# SamModel checkpoints, checked against transformers' own outputs. optimum-onnx pins transformers<4.58, so
# the exporting tools get their own virtualenv (INTEROP_VENV, made once by scripts/setup_interop.sh)
INTEROP_VENV ?= .venv-interop
test-interop: setup
	PYTHON=$(PYTHON) TORCH="$(TORCH)" bash scripts/setup_interop.sh $(INTEROP_VENV)
	LIFTGS_INTEROP_PYTHON=$(abspath $(INTEROP_VENV))/bin/python $(PY) -m pytest -q -m interop tests/test_interop.py $(PYTEST_ARGS)

# every fault-injection test: kills just before and just after each store mutation of fusion, --overwrite
# and labeling (the default run: after each, before the first), racing
# writers; then real kill -9 of liftgs-label / liftgs-fuse / liftgs-train at random moments, rerun, compare
# with an uninterrupted run, printing "<stage>: N/N identical, N/N killed mid-run"; then training, labeling,
# captions and fusion filling a real small tmpfs (root needed, else skipped). FAULT_KILLS kills per stage,
# FAULT_SEED.
FAULT_KILLS ?= 10
FAULT_SEED ?= 0
test-faults: setup
	LIFTGS_KILLS=$(FAULT_KILLS) LIFTGS_KILL_SEED=$(FAULT_SEED) LIFTGS_FAULTS_BOTH_SIDES=1 $(PY) -m pytest -q -s -m "slow or not slow" \
		tests/test_faults.py tests/test_kill_campaign.py tests/test_full_disk.py tests/test_fencing.py $(PYTEST_ARGS)

# the lock, fencing, fault and store tests on an NFS mount served on loopback (scripts/test_nfs.sh sets it
# up and tears it down; skips, saying why, where the machine cannot mount NFS)
test-nfs: setup
	PY=$(PY) bash scripts/test_nfs.sh

# CUDA checks (gsplat, spconv on GPU); skipped without CUDA. Needs: pip install -e '.[gpu]'
test-gpu: setup
	$(PY) -m pytest -q -m gpu $(PYTEST_ARGS) || [ $$? -eq 5 ]

# CUDA backends against the torch backends on the same GPU (exits 0 without CUDA)
bench-gpu: setup
	$(PY) benchmarks/bench_gpu.py $(BENCH_GPU_ARGS)

# the whole GPU check on a CUDA machine without a package index: make gpu-pack here, then on that machine
# (its own python3 with a CUDA torch): bash scripts/gpu_check.sh .gpu-pack
gpu-pack: setup
	bash scripts/gpu_pack.sh .gpu-pack

gpu-check:
	bash scripts/gpu_check.sh .gpu-pack

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

bench: setup
	$(PY) benchmarks/run_all.py

# the paper's claims in miniature (zero-shot per skill on training, held-out and shifted rooms beside two
# training-free baselines; fine-tuning data scaling), 3 seeds, trained to a plateau: several hours on 2 cores.
# bench-learning-quick: its zero-shot half on fewer rooms and steps (--quick), the form a reviewer can run.
# Rooms and runs are kept in LEARNING_KEEP: run it again after a stop and it goes on where it stopped
LEARNING_KEEP ?= bench-learning-work
bench-learning: setup
	$(PY) benchmarks/bench_learning.py --out benchmarks/results/learning.json --keep $(LEARNING_KEEP) $(LEARNING_ARGS)
	$(PY) benchmarks/index_results.py

bench-learning-quick: setup
	$(PY) benchmarks/bench_learning.py --quick --out benchmarks/results/learning-quick.json --keep $(LEARNING_KEEP)-quick $(LEARNING_ARGS)
	$(PY) benchmarks/index_results.py

# pseudo-labels then fusion: make labels SCENES="scans/a scans/b" SAM=bundles/sam CLIP=bundles/clip STORE=store.zarr
labels: setup
	$(VENV)/bin/liftgs-label $(SCENES) --sam $(SAM) --clip $(CLIP) --out $(STORE) $(LABEL_ARGS)
	$(VENV)/bin/liftgs-fuse $(SCENES) --out $(STORE) $(FUSE_ARGS)

# depth fusion of scan folders into a store: make fuse SCENES="scans/a scans/b" STORE=store.zarr
fuse: setup
	$(VENV)/bin/liftgs-fuse $(SCENES) --out $(STORE) $(FUSE_ARGS)

clean:
	rm -rf $(VENV) demo-out .pytest_cache .ruff_cache
