#!/usr/bin/env bash
# Every CUDA check in one run (gsplat and spconv against the torch backends, bf16 training, a query, the GPU
# benchmark), on a machine with a GPU, a CUDA build of torch and nvcc, and no package index: the pack from
# scripts/gpu_pack.sh brings spconv, gsplat, zarr, a training store and the stub CLIP.
#
#   bash scripts/gpu_check.sh [PACK_DIR]      # at most DEADLINE_S (560) seconds
#
# gsplat's JIT build is the longest step: its slowest file took 53 s on one core of the CPU machine
# (benchmarks/RESULTS.md), so a minute or two with 16 cores.
#
# 1. installs the pack into /tmp, prints the card and versions;
# 2. starts gsplat's CUDA build in the background and meanwhile, without gsplat on the path: spconv's GPU
#    tests, then liftgs-train on CUDA with spconv, the torch renderer and bf16 autocast;
# 3. when gsplat is built: every GPU test (tests/test_gpu.py), liftgs-train with gsplat + spconv,
#    liftgs-query on that run, and benchmarks/bench_gpu.py (CUDA vs torch backends, fp32 vs bf16).
# Everything goes to $OUT/gpu-check.log (OUT defaults to gpu-check-out/); bench rows to
# $OUT/gpu-results.md for benchmarks/RESULTS.md. A step that fails is reported and the next one runs.
set -u
cd "$(dirname "$0")/.."
PACK=${1:-.gpu-pack}
PY=${PY:-python3}
OUT_DIR=${OUT:-gpu-check-out}
SITE=/tmp/liftgs-gpu-site
GSPLAT_SITE=/tmp/liftgs-gpu-gsplat
mkdir -p "$OUT_DIR"
exec > >(tee "$OUT_DIR/gpu-check.log") 2>&1
export PYTHONUNBUFFERED=1 MAX_JOBS=${MAX_JOBS:-$(nproc)}
export TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-$($PY -c 'import torch; print("%d.%d" % torch.cuda.get_device_capability())' 2>/dev/null || echo 9.0)}
failed=()
step() { echo; echo "=== $(date +%T) $*"; }
DEADLINE_S=${DEADLINE_S:-560}  # the whole check, so it ends inside a 10-minute call with time to copy back
run() {  # run NAME TIMEOUT_S COMMAND...: a step that may fail without stopping the check
  local name=$1 limit=$2
  shift 2
  step "$name"
  local left=$((DEADLINE_S - SECONDS - 10))
  if [ "$left" -lt 20 ]; then
    echo "--- $name: skipped, ${DEADLINE_S} s deadline reached"
    failed+=("$name (not run: deadline)")
    return
  fi
  [ "$limit" -le "$left" ] || limit=$left
  local t0=$SECONDS
  timeout "$limit" "$@"
  local rc=$?
  echo "--- $name: exit $rc after $((SECONDS - t0)) s"
  [ "$rc" -eq 0 ] || failed+=("$name (exit $rc)")
}

step "install the pack"
test -f "$PACK/site.tar.xz" || { echo "no $PACK/site.tar.xz: run scripts/gpu_pack.sh first"; exit 2; }
here=$($PY -c 'import sys; print("%d.%d" % sys.version_info[:2])')
if [ "$here" != "$(cat "$PACK/python-version")" ]; then
  echo "the pack is for Python $(cat "$PACK/python-version"), $PY is $here: PY_VERSION=$here bash scripts/gpu_pack.sh"
  exit 2
fi
rm -rf "$SITE" "$GSPLAT_SITE" && mkdir -p "$SITE" "$GSPLAT_SITE"
tar -xJf "$PACK/site.tar.xz" -C "$SITE" && tar -xJf "$PACK/gsplat.tar.xz" -C "$GSPLAT_SITE" || exit 2
# this checkout as the installed `liftgs` namespace (pyproject.toml's package-dir, without pip): liftgs/ with
# the repository's folders linked in; PYTHONSAFEPATH keeps the checkout's own liftgs/ (the bare namespace
# package, no subpackages beside it) off the front of sys.path
mkdir -p "$SITE/liftgs" && cp liftgs/*.py "$SITE/liftgs/"
for folder in schemas labeler trainer inference evaluation viewer pipelines; do ln -s "$PWD/$folder" "$SITE/liftgs/$folder"; done
export PYTHONPATH="$SITE" PYTHONSAFEPATH=1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
$PY - <<'EOF'
import platform
import torch
print(f"python {platform.python_version()}, torch {torch.__version__}, CUDA {torch.version.cuda}, "
      f"device {torch.cuda.get_device_name() if torch.cuda.is_available() else 'none'}")
for name in ("spconv", "cumm", "zarr", "onnxruntime"):
    try:
        module = __import__(name)
        print(f"{name} {getattr(module, '__version__', '?')}")
    except Exception as exc:  # report and go on: the steps below say what it breaks
        print(f"{name}: cannot import: {exc!r}")
EOF

step "gsplat: CUDA build started in the background (TORCH_CUDA_ARCH_LIST=$TORCH_CUDA_ARCH_LIST)"
(
  PYTHONPATH="$GSPLAT_SITE:$PYTHONPATH" timeout $((DEADLINE_S > 300 ? DEADLINE_S - 150 : DEADLINE_S / 2)) $PY -c '
import time
t = time.time()
from gsplat.cuda._backend import _C
assert _C is not None, "gsplat found no CUDA toolkit (nvcc)"
print(f"gsplat CUDA build: done in {time.time() - t:.0f} s")
' >"$OUT_DIR/gsplat-build.log" 2>&1
  echo $? >/tmp/liftgs-gsplat-build.rc
) &
build=$!

run "spconv GPU tests" 180 $PY -m pytest -q -p no:cacheprovider -m gpu tests/test_gpu.py -k spconv
run "liftgs-train on CUDA: spconv, torch renderer, bf16" 240 \
  $PY -m liftgs.trainer.cli --store "$PACK/store.zarr" --out /tmp/liftgs-run-torch-render --overwrite \
  --steps 20 --device cuda

step "waiting for the gsplat build"
wait $build
tail -n 30 "$OUT_DIR/gsplat-build.log"
if [ "$(cat /tmp/liftgs-gsplat-build.rc)" = 0 ]; then
  export PYTHONPATH="$GSPLAT_SITE:$PYTHONPATH"
else
  failed+=("gsplat build (exit $(cat /tmp/liftgs-gsplat-build.rc); see gsplat-build.log)")
fi
run "every GPU test" 240 $PY -m pytest -q -p no:cacheprovider -m gpu tests/test_gpu.py -rs
run "liftgs-train on CUDA: gsplat, spconv, bf16" 180 \
  $PY -m liftgs.trainer.cli --store "$PACK/store.zarr" --out /tmp/liftgs-run-gsplat --overwrite --steps 20 --device cuda
run "liftgs-query on CUDA" 120 $PY -m liftgs.inference.cli --ckpt /tmp/liftgs-run-gsplat --clip "$PACK/clip" \
  --store "$PACK/store.zarr" --scene synth0000_00 --out /tmp/liftgs-query --device cuda "the red box" "a blue ball"
cp /tmp/liftgs-query/answers.json "$OUT_DIR/query-answers.json" 2>/dev/null  # $OUT: 8 files at most

run "bench_gpu" 300 $PY benchmarks/bench_gpu.py --store "$PACK/store.zarr" --steps 20 \
  --markdown "$OUT_DIR/gpu-results.md"

step "summary"
status=0
if [ ${#failed[@]} -eq 0 ]; then
  echo "gpu_check: every step passed"
else
  printf 'gpu_check: failed: %s\n' "${failed[@]}"
  status=1
fi
sleep 1  # let tee write the last lines to gpu-check.log
exit $status
