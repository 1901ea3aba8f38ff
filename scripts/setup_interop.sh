#!/usr/bin/env bash
# The exporting tools users run, in their own virtualenv (make test-interop): optimum-onnx pins
# transformers<4.58 while liftgs' dev tools use transformers 5, so they cannot share .venv. torch is the
# same pinned CPU build as .venv's; sentencepiece + protobuf so transformers 4.x opens SigLIP's tokenizer;
# pillow, without which optimum cannot load an image processor and silently leaves preprocessor_config.json
# out of an image-to-text export (as a user with transformers' vision extra never sees). samexporter's
# export_sam2 over the `sam2` package, both without their declared dependencies: sam2 wants torchvision, which
# has no build for this CPU torch and which neither its model building nor samexporter's export imports.
#
#   bash scripts/setup_interop.sh [VENV]        # default .venv-interop; a few minutes the first time
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${1:-.venv-interop}
PYTHON=${PYTHON:-python3.11}
TORCH=${TORCH:-torch==2.13.0}
STAMP="$VENV/.liftgs-interop-3"  # -2: pillow added; -3: sam2 + samexporter
if [ -f "$STAMP" ]; then
  exit 0
fi
test -x "$VENV/bin/python" || "$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q "$TORCH"
"$VENV/bin/python" -m pip install -q "optimum-onnx[onnxruntime]==0.1.0" "sentencepiece>=0.2" "protobuf>=4" "pillow>=10"
"$VENV/bin/python" -m pip install -q --no-deps "sam2==1.1.0" "samexporter==0.5.0"
"$VENV/bin/python" -m pip install -q "hydra-core>=1.3" "iopath>=0.1.10" "omegaconf>=2.3"
"$VENV/bin/optimum-cli" --help >/dev/null
"$VENV/bin/python" -c "import sam2.build_sam, samexporter.export_sam2"
"$VENV/bin/python" -c "import transformers, optimum; print('interop tools: transformers', transformers.__version__)"
touch "$STAMP"
