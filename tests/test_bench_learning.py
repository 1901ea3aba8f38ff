"""The learning benchmark's early stopping (benchmarks/bench_learning.py `train_to_plateau`): a run stopped
mid-way and started again ends as the uninterrupted run does, and kept runs with other settings are
refused. Its runs take an hour each on 2 cores, so a stop must not throw one away."""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from liftgs.trainer.data.dataset import DataConfig
from liftgs.trainer.train import TrainConfig

ROOT = Path(__file__).resolve().parents[1]
CONFIG = TrainConfig(
    steps=6, checkpoint_every=6, warmup=1, lr=1e-3, preview_every=0, data=DataConfig(width=32, height=24)
)


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_learning", ROOT / "benchmarks" / "bench_learning.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_learning"] = module  # as an import registers it (its dataclasses look it up)
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop("bench_learning", None)


def weight_sum(model: torch.nn.Module) -> float:
    """A score that moves with every step and repeats exactly for the same weights."""
    return float(sum(p.double().abs().sum() for p in model.parameters()))


class StoppedError(Exception):
    """Stands in for the benchmark being killed."""


def test_a_stopped_run_goes_on_and_ends_as_an_uninterrupted_one(bench, labeled_store, tmp_path: Path):
    straight_best, straight = bench.train_to_plateau(
        [labeled_store], tmp_path / "straight", CONFIG, weight_sum, eval_every=2, patience=5
    )
    assert [h[0] for h in straight] == [2, 4, 6]

    calls = []

    def killed_while_scoring_step_4(model: torch.nn.Module) -> float:
        calls.append(1)
        if len(calls) == 2:  # piece 2's checkpoint is written, its score is not
            raise StoppedError
        return weight_sum(model)

    run = tmp_path / "run"
    with pytest.raises(StoppedError):
        bench.train_to_plateau([labeled_store], run, CONFIG, killed_while_scoring_step_4, 2, 5)
    assert not (run / "history.json").exists()
    assert [h[0] for h in json.loads((run / "progress.json").read_text())["history"]] == [2]
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 4

    best, history = bench.train_to_plateau([labeled_store], run, CONFIG, weight_sum, 2, 5)
    assert [(s, v) for s, v, _ in history] == [(s, v) for s, v, _ in straight]
    assert not (run / "progress.json").exists()
    kept = torch.load(best, weights_only=True)
    for name, value in torch.load(straight_best, weights_only=True)["model"].items():
        assert torch.equal(kept["model"][name], value), name

    # finished: reused as it is; other settings: refused, never mixed into it
    assert bench.train_to_plateau([labeled_store], run, CONFIG, weight_sum, 2, 5)[1] == history
    with pytest.raises(SystemExit, match="other settings"):
        bench.train_to_plateau([labeled_store], run, CONFIG, weight_sum, 2, patience=1)


def test_a_run_stopped_after_its_last_piece_trains_no_further(bench, labeled_store, tmp_path: Path):
    """Patience ran out (recorded), then the stop came before the run was marked finished."""
    run = tmp_path / "run"
    falling = iter([3.0, 2.0, 1.0])
    _, history = bench.train_to_plateau([labeled_store], run, CONFIG, lambda m: next(falling), 2, 1)
    assert [h[0] for h in history] == [2, 4]  # one score without improvement: stopped
    record = json.loads((run / "history.json").read_text())
    (run / "history.json").unlink()
    (run / "progress.json").write_text(json.dumps({**record, "stopped": True}))
    _, again = bench.train_to_plateau([labeled_store], run, CONFIG, lambda m: pytest.fail("scored"), 2, 1)
    assert again == history
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 4


@pytest.mark.slow  # 8 s (make test-slow)
def test_a_step_budget_stops_on_the_full_schedule(bench, labeled_store, tmp_path: Path):
    """stop_step ends the run after that step of the config.steps schedule: the steps it trained are the
    uncapped run's (same learning rates, same weights), not a shorter schedule's."""
    _, straight = bench.train_to_plateau([labeled_store], tmp_path / "straight", CONFIG, weight_sum, 2, 5)
    run = tmp_path / "capped"
    _, capped = bench.train_to_plateau([labeled_store], run, CONFIG, weight_sum, 2, 5, stop_step=4)
    assert [(s, v) for s, v, _ in capped] == [(s, v) for s, v, _ in straight[:2]]
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 4
    with pytest.raises(SystemExit, match="other settings"):  # a lower cap cannot undo the steps it trained
        bench.train_to_plateau([labeled_store], run, CONFIG, weight_sum, 2, 5, stop_step=2)


@pytest.mark.slow  # 10 s (make test-slow)
def test_a_raised_step_budget_goes_on_as_the_uncapped_run(bench, labeled_store, tmp_path: Path):
    """A finished run under a step budget, asked for again with the budget dropped, trains the remaining
    pieces only and ends as the run that never had the budget: same scores, same best weights."""
    straight_best, straight = bench.train_to_plateau(
        [labeled_store], tmp_path / "straight", CONFIG, weight_sum, 2, 5
    )
    run = tmp_path / "capped"
    bench.train_to_plateau([labeled_store], run, CONFIG, weight_sum, 2, 5, stop_step=2)
    scored = []

    def counted(model: torch.nn.Module) -> float:
        scored.append(1)
        return weight_sum(model)

    best, raised = bench.train_to_plateau([labeled_store], run, CONFIG, counted, 2, 5)
    assert len(scored) == 2  # pieces 2 and 3 only: piece 1 was not trained again
    assert [(s, v) for s, v, _ in raised] == [(s, v) for s, v, _ in straight]
    kept = torch.load(best, weights_only=True)
    for name, value in torch.load(straight_best, weights_only=True)["model"].items():
        assert torch.equal(kept["model"][name], value), name
    assert bench.train_to_plateau([labeled_store], run, CONFIG, counted, 2, 5)[1] == raised  # now finished
    assert len(scored) == 2


def test_stops_after_patience_budget_and_step_cap(bench):
    """The stopping rule on (step, score, seconds) histories: patience counts scores since the first
    best; the time budget refuses a piece as long as the last that would end past it."""
    rising = [(2, 0.1, 10), (4, 0.2, 20)]
    assert not bench.stops_after(rising, patience=1, budget_s=None, stop_step=None)
    assert bench.stops_after([*rising, (6, 0.2, 30)], 1, None, None)  # a tie is no improvement
    assert not bench.stops_after([*rising, (6, 0.2, 30)], 2, None, None)
    assert not bench.stops_after(rising, 5, budget_s=30, stop_step=None)  # next piece ends at 30
    assert bench.stops_after(rising, 5, budget_s=29, stop_step=None)
    assert bench.stops_after(rising, 5, None, stop_step=4)
    assert not bench.stops_after(rising, 5, None, stop_step=6)
    # the grounding run of 2026-12-24 (steps 100-700): patience 3 would have stopped it at 400 on the
    # early dip; with min_step 1000 it goes on, and stops at the first score from then on 3 past the best
    dip = [(100, 0.108, 1), (200, 0.091, 2), (300, 0.066, 3), (400, 0.099, 4), (500, 0.102, 5)]
    assert bench.stops_after(dip[:4], 3, None, None)
    assert not bench.stops_after(dip, 3, None, None, min_step=1000)
    late = [*dip, (1000, 0.101, 10), (1100, 0.1, 11), (1200, 0.1, 12)]
    assert bench.stops_after(late, 3, None, None, min_step=1000)


def test_stub_bundles_are_built_once_per_work_folder(bench, tmp_path: Path):
    """A kept work folder's bundles are never rewritten by a later (or a concurrent) start."""
    first = bench.stub_bundles(tmp_path)
    assert set(first) == {"sam", "sam-batched", "clip", "captioner"}
    files = {f: f.stat().st_mtime_ns for f in (tmp_path / "bundles").rglob("*") if f.is_file()}
    assert bench.stub_bundles(tmp_path) == first
    assert {f: f.stat().st_mtime_ns for f in files} == files
    assert [p.name for p in tmp_path.iterdir()] == ["bundles"]  # no half-built folder left beside it


def test_name_answers_reads_each_category_names_own_slot(bench):
    """The text slot of category classes[k] is row m - len(classes) + k; its answer is p(own name) under
    the softmax over names + no-match, split by whether the room has the category."""
    from liftgs.labeler.synth.style import GROUNDING
    from liftgs.trainer.model.decoder import Prediction

    classes = bench.object_classes(GROUNDING)
    k = len(classes)
    assert k == 9
    corr = torch.randn(3 + k, k + 1, generator=torch.Generator().manual_seed(0))
    pred = Prediction(torch.zeros(3 + k, 5), corr, text_slots=k)
    present = {classes[0], classes[2]}
    have, lack = bench.name_answers(pred, present, classes)
    own = [float(corr[3 + i].softmax(-1)[i]) for i in range(k)]
    assert have == pytest.approx([own[0], own[2]])
    assert lack == pytest.approx([p for i, p in enumerate(own) if i not in (0, 2)])
    assert bench.name_answers(Prediction(torch.zeros(3, 5), corr[:3]), present, classes) == ([], [])


def test_finetune_runs_of_other_settings_are_kept_beside_the_defaults(bench):
    """Default settings keep the names of the runs kept before; every setting that differs names its run."""
    args = argparse.Namespace(text_no_match=0.1, finetune_match_learnable=False, finetune_lr=1e-3)
    assert bench.finetune_run_name(args, 2, 0.2, "scratch", "-absent4") == "ft-2-0.2-scratch"
    assert bench.finetune_run_name(args, 2, 0.2, "pretrained", "-absent4") == "ft-2-0.2-pretrained-absent4"
    other = argparse.Namespace(text_no_match=1.0, finetune_match_learnable=True, finetune_lr=3e-4)
    name = bench.finetune_run_name(other, 0, 1.0, "pretrained", "")
    assert name == "ft-0-1.0-pretrained-tnm1.0-ml-lr0.0003"


def test_tables_show_the_pretrained_model_before_fine_tuning(bench, capsys):
    """The 0% row (the pretrained model scored by the fine-tuning metrics before any 3D label) comes first,
    pretrained only, mean ± sample std over its seeds."""
    metrics = {"AP50": 0.1, "Acc@0.25": 0.2, "Acc@0.5": 0.1, "absent_p": 0.3, "present_p": 0.6}
    tune = [
        {"seed": s, "ratio": 0.0, "init": "pretrained", "best_step": 0, "mAP": m, **metrics}
        for s, m in ((0, 0.1), (1, 0.3))
    ] + [
        {"seed": 0, "ratio": 0.1, "init": i, "mAP": 0.5, "best_step": b, "step_cap": 300, **metrics}
        for i, b in (("scratch", 300), ("pretrained", 100))
    ]
    bench.print_tables([], tune, [0.1])
    out = capsys.readouterr().out
    assert [line.split(" | ")[-1] for line in out.splitlines() if line.startswith("| 10% ")] == [
        "1 of 1 |",  # scratch's best step is the cap: it was still improving
        "0 of 1 |",
    ]
    assert "(a) zero-shot, mean ± sample std (ddof=1) over seeds [] (not pretrained):" in out  # no rows given
    rows = [line for line in out.splitlines() if line.startswith("| 0% ")]
    assert rows == [  # mAP 0.1 and 0.3: sample std 0.141 (population std: 0.100)
        "| 0% | pretrained | 2 | 0.200 ± 0.141 | 0.100 ± 0.000 | 0.200 ± 0.000 | 0.100 ± 0.000 | "
        "0.300 ± 0.000 / 0.600 ± 0.000 | - |"
    ]


def test_the_splits_never_share_a_room_and_no_setting_makes_them(bench):
    """Held-out discipline: each split's rooms come from its own seed range; asking a split for more rooms
    than its range holds is refused (before, --train-rooms 101 trained on the first held-out room)."""
    ranges = bench.SPLIT_RANGES
    names = sorted(ranges)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            assert set(ranges[a]).isdisjoint(ranges[b]), (a, b)
    assert bench.split_seeds("train", 100) == list(range(100))
    assert bench.split_seeds("heldout", 16) == list(range(100, 116))  # the development rooms, as before
    with pytest.raises(SystemExit, match="--train-rooms 101: the train split holds at most 100 rooms"):
        bench.split_seeds("train", 101)
    with pytest.raises(SystemExit, match="--heldout-rooms 400001"):
        bench.split_seeds("final", 400_001)
    final = set(bench.split_seeds("final", 16))
    used = set(range(0, 100)) | set(range(100, 500)) | set(range(500, 100_000))
    assert final and final.isdisjoint(used)
    # room samples: seed k's rooms are the k-th block of the range, disjoint from the others'
    samples = [set(bench.split_seeds("train", 24, k)) for k in range(4)]
    assert samples[0] == set(range(24)) and all(
        a.isdisjoint(b) for a in samples for b in samples if a is not b
    )
    with pytest.raises(SystemExit, match="--train-rooms 24 for room sample 4: the train split"):
        bench.split_seeds("train", 24, 4)
    assert set(bench.split_seeds("shifted", 4, 2)) <= set(ranges["shifted"])


def test_the_spread_over_seeds_is_the_sample_standard_deviation(bench):
    import statistics

    values = [0.522, 0.861, 0.656]
    rows = [{"iou": v, "seed": s} for s, v in enumerate(values)] + [{"iou": None, "seed": 9}]
    expected = f"{statistics.mean(values):.3f} ± {statistics.stdev(values):.3f}"  # n - 1 in the denominator
    assert bench.mean_std(rows, "iou") == expected == "0.680 ± 0.171"
    assert bench.mean_std(rows[:1], "iou") == "0.522 (one seed)"
    assert bench.mean_std([], "iou") == "-"


def test_the_colour_lookup_baseline_takes_the_largest_piece_of_the_querys_colour(bench):
    """Baseline (a): nearest palette chromaticity (shading does not change it), the query's largest piece."""
    from liftgs.labeler.synth.palette import ALL_COLORS

    red, blue = np.array(ALL_COLORS["red"], np.float32), np.array(ALL_COLORS["blue"], np.float32)
    rgb = np.stack([red, red * 0.4, red * 0.7, blue, red]).astype(np.uint8)  # shaded reds stay red
    xyz = np.array([[0, 0, 0], [0.05, 0, 0], [0.1, 0, 0], [0.15, 0, 0], [3, 0, 0]], np.float32)
    red_mask, blue_mask, green_mask, none = bench.colour_masks(rgb, xyz, ["red", "blue", "green", None])
    assert red_mask.tolist() == [True, True, True, False, False]  # the far red point is another piece
    assert blue_mask.tolist() == [False, False, False, True, False]
    assert not green_mask.any() and not none.any()  # no colour word: nothing to look up
    assert bench.colour_word("the red box") == "red" and bench.colour_word("the box") is None


def test_tables_show_each_skill_and_the_no_match_f1(bench, capsys):
    """The zero-shot table has a column per skill and the no-match F1 with its precision and recall,
    mean ± sample std over the rows' seeds (room samples), baselines included."""
    row = {"mask_iou": 0.5, "unique_colour.mask_iou": 0.9, "shared_colour.mask_iou": 0.4}
    rows = [
        {"seed": s, "model": "lifting", "split": "heldout", **row, "category.mask_iou": c}
        | {"absent.no_match_f1": 0.5, "absent.no_match_precision": 0.4, "absent.no_match_recall": None}
        for s, c in ((0, 0.1), (1, 0.3))
    ]
    bench.print_tables(rows, [], [])
    out = capsys.readouterr().out
    assert (
        "| model | rooms | unique colour IoU | shared colour IoU | category-only IoU | no match F1 (P / R) |"
        in out
    )
    line = next(x for x in out.splitlines() if x.startswith("| lifting (no training) | heldout | 0.900"))
    assert line == (
        "| lifting (no training) | heldout | 0.900 ± 0.000 | 0.400 ± 0.000 | 0.200 ± 0.141 | "
        "0.500 ± 0.000 (0.400 ± 0.000 / -) |"
    )


def test_a_kept_run_from_before_a_new_defaulted_field_is_reused(bench, labeled_store, tmp_path: Path):
    """A finished run recorded before the config gained a field (its text does not name it) is the same
    run when the field holds its default; with another value, or another value of a field it names, the
    run is refused."""
    assert ", absent_candidates=1" in repr(CONFIG)
    run = tmp_path / "run"
    run.mkdir()
    history = [[2, 1.0, 5], [4, 0.5, 9]]
    settings = {"config": repr(CONFIG), "eval_every": 2, "patience": 5, "budget_s": None}
    before_the_field = {**settings, "config": repr(CONFIG).replace(", absent_candidates=1", "")}
    (run / "history.json").write_text(json.dumps({"settings": before_the_field, "history": history}))

    def never(model: torch.nn.Module) -> float:
        pytest.fail("a reused run is not scored again")

    _, reused = bench.train_to_plateau([labeled_store], run, CONFIG, never, 2, 5)
    assert reused == [tuple(h) for h in history]
    harder = bench.replace(CONFIG, data=bench.replace(CONFIG.data, absent_candidates=4))
    with pytest.raises(SystemExit, match="other settings"):
        bench.train_to_plateau([labeled_store], run, harder, never, 2, 5)
    other_lr = {
        **settings,
        "config": repr(bench.replace(CONFIG, lr=2e-3)).replace(", absent_candidates=1", ""),
    }
    (run / "history.json").write_text(json.dumps({"settings": other_lr, "history": history}))
    with pytest.raises(SystemExit, match="other settings"):
        bench.train_to_plateau([labeled_store], run, CONFIG, never, 2, 5)
    (run / "history.json").write_text(
        json.dumps({"settings": {**before_the_field, "patience": 3}, "history": history})
    )
    with pytest.raises(SystemExit, match="other settings"):
        bench.train_to_plateau([labeled_store], run, CONFIG, never, 2, 5)
