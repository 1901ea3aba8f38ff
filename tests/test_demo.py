"""The README's main command, shrunk: every stage runs and the report has its numbers and pictures."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from click.testing import CliRunner

from liftgs.pipelines.demo import main as demo_main


@pytest.mark.slow  # about 2 minutes on 2 cores
def test_demo_end_to_end(tmp_path: Path):
    out = tmp_path / "demo"
    result = CliRunner().invoke(
        demo_main, ["--out", str(out), "--scenes", "1", "--frames", "6", "--train-steps", "4"]
    )
    assert result.exit_code == 0, result.output
    assert all(f"[{k}/9]" in result.output for k in range(1, 10))
    report = (out / "REPORT.md").read_text()
    for heading in ("## Pretraining", "## Zero-shot text queries", "## Evaluation"):
        assert heading in report
    pictures = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert len(pictures) == 2 and all((out / p).is_file() for p in pictures)
    assert (out / "eval" / "instseg.json").is_file() and (out / "eval" / "refer.json").is_file()
