"""The tables of `bench_learning.py` over several of its JSON files (e.g. seeds run in different sessions
with --first-seed): `.venv/bin/python benchmarks/combine_learning.py benchmarks/results/learning-*.json`.
A seed present in several files is taken from the last file named."""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_learning import print_tables


def main() -> None:
    zero, tune = {}, {}
    for name in sys.argv[1:]:
        data = json.loads(Path(name).read_text())
        for row in data["zero_shot"]:
            zero[(row["seed"], row["model"], row["split"])] = row
        for row in data["finetune"]:
            tune[(row["seed"], row["ratio"], row["init"])] = row
    ratios = sorted({key[1] for key in tune} - {0.0})  # 0.0: the pretrained model before fine-tuning
    print("files: " + ", ".join(sys.argv[1:]))
    print_tables(list(zero.values()), list(tune.values()), ratios)


if __name__ == "__main__":
    main()
