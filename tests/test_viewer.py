"""liftgs-view: the lifted pseudo-labels against a per-point reference, cameras against scipy, the page's
state driven as the GUI drives it (read-only on the store, answers equal to liftgs-query's), the CLI, and
(slow, `make test-viewer`) the page in headless Chromium: rendered, and a typed query that changes the
highlighted points."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from liftgs.schemas.store import Store
from liftgs.viewer.colours import UNLABELED, id_colours, semantics_overlay
from liftgs.viewer.lift import DEPTH_TOLERANCE, feature_basis, lift_labels, nearest_words
from liftgs.viewer.scene import display_sample, rotation_to_wxyz

ROOT = Path(__file__).resolve().parents[1]


def lift_reference(reader, xyz: np.ndarray, words: np.ndarray):
    """Point by point, frame by frame, float64: which frames see the point (depth within tolerance),
    the segment at its colour pixel, and the votes (features projected, nearest words)."""
    mean, basis = feature_basis(reader)
    votes = np.zeros(len(xyz), int)
    comps = np.zeros((len(xyz), 3))
    word_votes = np.zeros((len(xyz), len(words)), int)
    for t in range(reader.num_frames):
        f = reader.frame(t)
        feats = reader.segments(t).features.astype(np.float64)
        seg_words = [int(np.argmax([np.dot(w, g / np.linalg.norm(g)) for w in words])) for g in feats]
        w2c = np.linalg.inv(f.cam_to_world.astype(np.float64))
        for p, x in enumerate(xyz.astype(np.float64)):
            c = w2c[:3, :3] @ x + w2c[:3, 3]
            if c[2] <= 1e-6:
                continue
            ud, vd = (f.K_depth @ c)[:2] / c[2]
            ud, vd = int(np.rint(ud)), int(np.rint(vd))
            if not (0 <= ud < f.depth.shape[1] and 0 <= vd < f.depth.shape[0]):
                continue
            d = f.depth[vd, ud]
            if d <= 0 or abs(d - c[2]) > DEPTH_TOLERANCE:
                continue
            uc, vc = (f.K_color @ c)[:2] / c[2]
            h, w = f.semantics.shape
            s = f.semantics[min(max(int(np.rint(vc)), 0), h - 1), min(max(int(np.rint(uc)), 0), w - 1)]
            if s < 0:
                continue
            votes[p] += 1
            comps[p] += (feats[s] - mean) @ basis
            word_votes[p, seg_words[s]] += 1
    return votes, comps / np.maximum(votes, 1)[:, None], np.where(votes > 0, word_votes.argmax(1), -1)


@pytest.fixture(scope="module")
def vocabulary(stub_bundles, labeled_store):
    from liftgs.schemas.text_tower import ClipTextTower
    from liftgs.viewer.vocabulary import build_vocabulary, category_words

    clip = ClipTextTower(stub_bundles["clip"])
    return build_vocabulary(clip, category_words(labeled_store, labeled_store.scenes()))


def test_lifted_pseudo_labels_match_a_point_by_point_reference(labeled_store, vocabulary):
    reader = labeled_store.scene(labeled_store.scenes()[0])
    cloud = reader.chunk(0)
    pick = np.random.default_rng(0).choice(len(cloud.xyz), 300, replace=False)
    xyz = cloud.xyz[pick]
    lifted = lift_labels(reader, xyz, vocabulary.embeddings)
    votes, comps, words = lift_reference(reader, xyz, vocabulary.embeddings)
    assert (votes > 0).mean() > 0.5  # most fused points are seen by some labeled frame
    np.testing.assert_array_equal(lifted.votes, votes)
    np.testing.assert_allclose(lifted.components, comps, atol=1e-5)
    np.testing.assert_array_equal(lifted.word, words)
    # the stub CLIP sees colour only: over the whole cloud, an object's points carry its colour's name
    gt = json.loads((Path(reader.attrs["source_path"]) / "liftgs_gt.json").read_text())
    colour = {i["instance_id"]: i["color"] for i in gt["instances"]}
    words, inst = lift_labels(reader, cloud.xyz, vocabulary.embeddings).word, cloud.gt_instance
    on_object = (words >= 0) & np.isin(inst, list(colour))
    agree = [
        vocabulary.words[w] == colour[int(i)] for w, i in zip(words[on_object], inst[on_object], strict=True)
    ]
    assert on_object.sum() > 500 and np.mean(agree) > 0.8


def test_nearest_words_is_cosine_argmax():
    rng = np.random.default_rng(1)
    emb = rng.normal(size=(5, 8))
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    feats = rng.normal(size=(7, 8)) * rng.uniform(0.1, 10, size=(7, 1))
    best, cos = nearest_words(feats, emb)
    ref = (feats / np.linalg.norm(feats, axis=1, keepdims=True)) @ emb.T
    np.testing.assert_array_equal(best, ref.argmax(1))
    np.testing.assert_allclose(cos, ref.max(1), rtol=1e-5)


def test_camera_quaternions_match_scipy():
    for R in Rotation.random(50, random_state=2).as_matrix():
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        ref = np.array([w, x, y, z]) * (1 if w >= 0 else -1)
        np.testing.assert_allclose(rotation_to_wxyz(R), ref, atol=1e-9)


def test_display_sample_is_bounded_seeded_and_complete_below_the_cap():
    np.testing.assert_array_equal(display_sample(10, 100), np.arange(10))
    a, b = display_sample(100_000, 5000), display_sample(100_000, 5000)
    assert len(a) == 5000 and len(np.unique(a)) == 5000 and np.all(np.diff(a) > 0)
    np.testing.assert_array_equal(a, b)


def test_semantics_overlay_tints_segments_outlines_them_and_leaves_the_rest():
    color = np.full((6, 8, 3), 100, np.uint8)
    sem = -np.ones((6, 8), np.int32)
    sem[1:5, 1:4] = 0
    sem[1:5, 4:7] = 1
    out = semantics_overlay(color, sem, alpha=0.5)
    assert np.all(out[0, 0] == 100)  # no segment, not on an edge
    inner = (0.5 * 100 + 0.5 * id_colours(np.array([0]))[0].astype(float)).round()
    np.testing.assert_array_equal(out[2, 2], inner)
    assert np.all(out[2, 4] == 255)  # the boundary between the two segments
    assert np.all(id_colours(np.array([-1]))[0] == UNLABELED)
    assert len({tuple(c) for c in id_colours(np.arange(40))}) == 40


def store_snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*")}


@pytest.fixture(scope="module")
def viewer(labeled_store, trained_run, stub_bundles, vocabulary):
    """The page over labeled_store with the trained run's model, opened read-only, on a free port."""
    from liftgs.schemas.text_tower import ClipTextTower
    from liftgs.viewer.app import Viewer, ViewerOptions
    from liftgs.viewer.queries import QueryEngine

    before = store_snapshot(labeled_store.root)
    engine = QueryEngine(trained_run, ClipTextTower(stub_bundles["clip"]), "cpu")
    store = Store.open(labeled_store.root, read_only=True)
    app = Viewer(store, None, engine, vocabulary, trained_run, ViewerOptions(port=0, max_points=5000))
    yield app
    app.close()
    assert store_snapshot(labeled_store.root) == before, "the viewer changed the store"


def test_viewer_panels_follow_the_store(viewer, labeled_store):
    reader = labeled_store.scene(viewer.scene)
    assert viewer.url.startswith("http://127.0.0.1:")
    assert len(viewer.point_colours) == min(5000, len(reader.chunk(0).xyz))
    assert set(viewer.data.available()) >= {
        "rgb",
        "chunk",
        "gt instance",
        "gt category",
        "pseudo-label words",
    }
    seen = {}
    for colouring in viewer.data.available():
        viewer.set_colouring(colouring)
        seen[colouring] = viewer.point_colours.copy()
        assert seen[colouring].shape == (len(viewer.data.shown), 3)
    assert not np.array_equal(seen["rgb"], seen["gt instance"])
    with pytest.raises(ValueError, match="no 'sparkles' colouring"):
        viewer.set_colouring("sparkles")
    viewer.set_colouring("rgb")
    viewer.show_frame(reader.num_frames - 1)
    assert viewer.frame_row == reader.num_frames - 1
    table = viewer.segment_table.content
    segments = reader.segments(reader.num_frames - 1)
    assert f"{len(segments.area)} segments" in table
    assert str(int(segments.area.max())) in table
    assert any(name in table for name in ("wall", "floor", "box", "table", "sphere"))
    assert len(viewer.data.cameras) == reader.num_frames


def test_viewer_answers_equal_liftgs_query_and_highlight_the_mask(
    viewer, labeled_store, trained_run, stub_bundles, tmp_path
):
    from liftgs.inference.answer import answer_queries

    query = "the red box"
    before = viewer.point_colours.copy()
    answer = viewer.ask(query)
    answer_queries(trained_run, stub_bundles["clip"], labeled_store.root, viewer.scene, [query], tmp_path)
    expected = np.load(tmp_path / "masks.npz")["masks"][0]
    np.testing.assert_array_equal(answer.mask, expected)
    hit = answer.mask[viewer.data.shown]
    assert np.all(viewer.point_colours[hit] == [255, 63, 25]) or np.all(
        viewer.point_colours[hit] == (np.array([1.0, 0.25, 0.1]) * 255).astype(np.uint8)
    )
    assert not np.array_equal(before, viewer.point_colours)
    assert query in viewer.answer_info.content and "score" in viewer.answer_info.content
    viewer.ask("the blue sphere")
    assert len(viewer.answers) == 2 and viewer.answer_picker.value.startswith("1:")
    viewer.show_answer(0)
    assert viewer.answer.query == query


def test_a_gaussian_splat_file_is_drawn_in_place_of_the_points(
    labeled_store, trained_run, stub_bundles, tmp_path
):
    """liftgs-view --gaussians: the 3DGS PLY liftgs-query writes, read back and drawn as viser splats;
    its checkbox swaps splats and points."""
    import liftgs
    from liftgs.viewer.app import Viewer, ViewerOptions

    model = liftgs.load(trained_run, clip=stub_bundles["clip"], device="cpu")
    scene = labeled_store.scenes()[0]
    path = model.write_gaussians(model.encode(liftgs.store_cloud(labeled_store, scene)), tmp_path / "g.ply")
    store = Store.open(labeled_store.root, read_only=True)
    app = Viewer(store, scene, options=ViewerOptions(port=0, max_points=5000), gaussians=path)
    try:
        assert app._splats is not None and app._splats.visible
        assert len(app.gaussian_cloud.means) == len(store.scene(scene).chunk(0).xyz)
        assert app.gaussian_toggle.label.startswith("Gaussians (")
        app.show_gaussians(False)
        assert not app._splats.visible
    finally:
        app.close()


def test_captions_are_listed_shown_per_segment_and_asked_in_one_click(
    stub_bundles, synth_scan, trained_run, vocabulary, tmp_path_factory
):
    """A store labeled with --captioner: the scene panel lists its caption vocabulary (counted here
    independently over every frame's segments), the segment table shows each segment's caption beside its
    nearest words, and a caption picked in the Query tab is asked as the query."""
    from collections import Counter

    from liftgs.labeler.cli import main as label_main
    from liftgs.labeler.fuse_cli import main as fuse_main
    from liftgs.schemas.text_tower import ClipTextTower
    from liftgs.viewer.app import Viewer, ViewerOptions
    from liftgs.viewer.queries import QueryEngine

    out = tmp_path_factory.mktemp("captioned") / "store.zarr"
    args = [str(synth_scan), "--sam", str(stub_bundles["sam-batched"]), "--clip", str(stub_bundles["clip"])]
    fast = [
        "--set",
        "amg.points_per_side=12",
        "--frame-stride",
        "3",
        "--captioner",
        str(stub_bundles["captioner"]),
    ]
    result = CliRunner().invoke(label_main, [*args, "--out", str(out), *fast])
    assert result.exit_code == 0, result.output
    assert CliRunner().invoke(fuse_main, [str(synth_scan), "--out", str(out)]).exit_code == 0
    store = Store.open(out, read_only=True)
    reader = store.scene(synth_scan.name)
    counts = Counter(c for row in range(reader.num_frames) for c in reader.segments(row).captions)
    engine = QueryEngine(trained_run, ClipTextTower(stub_bundles["clip"]), "cpu")
    app = Viewer(store, None, engine, vocabulary, None, ViewerOptions(port=0, max_points=5000))
    try:
        assert dict(app.captions) == dict(counts) and app.captions[0][1] == max(counts.values())
        top = app.captions[0][0]
        assert f"- {top} ({counts[top]})" in app.caption_info.content
        assert app.caption_picker.options[1] == top
        segments = reader.segments(0)
        largest = int(np.argmax(segments.area))
        assert "caption |" in app.segment_table.content.splitlines()[2]
        assert f"| {largest} | {int(segments.area[largest])} |" in app.segment_table.content
        assert segments.captions[largest] in app.segment_table.content
        answer = app.ask_caption(top)
        assert app.query_text.value == top and app.answers[-1].query == top
        data = app.data
        np.testing.assert_array_equal(answer.mask, engine.answer(app.scene, data.xyz, data.rgb, top).mask)
    finally:
        app.close()


def test_liftgs_view_cli_errors_and_serves_on_loopback(labeled_store, tmp_path):
    from liftgs.viewer.cli import main

    result = CliRunner().invoke(main, [str(tmp_path)])
    assert result.exit_code == 2 and "not a liftgs store" in result.output
    result = CliRunner().invoke(main, [str(labeled_store.root), "--ckpt", str(tmp_path)])
    assert result.exit_code == 2 and "--ckpt needs --clip" in result.output
    result = CliRunner().invoke(main, [str(labeled_store.root), "--scene", "nope"])
    assert result.exit_code == 2 and "no scene 'nope'" in result.output
    cli = Path(sys.executable).parent / "liftgs-view"
    proc = subprocess.Popen(
        [str(cli), str(labeled_store.root), "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        lines = []
        deadline = time.time() + 60
        while time.time() < deadline and not any("serving" in line for line in lines):
            lines.append(proc.stdout.readline())
        line = next(line for line in lines if "serving" in line)
        assert "http://127.0.0.1:" in line and "this machine only" in line
    finally:
        proc.terminate()
        proc.wait(timeout=30)


# ---- in a real browser (make test-viewer) ----------------------------------------------------------------
CHROMIUM = os.environ.get("LIFTGS_CHROMIUM", "/usr/bin/chromium")
CHROMEDRIVER = os.environ.get("LIFTGS_CHROMEDRIVER", "/usr/bin/chromedriver")


def headless_chromium(width: int = 1280, height: int = 800):
    pytest.importorskip("selenium")
    if not (shutil.which(CHROMIUM) and shutil.which(CHROMEDRIVER)):
        pytest.skip(f"no {CHROMIUM} / {CHROMEDRIVER}: run `make test-viewer` (installs Debian's chromium)")
    from selenium import webdriver

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-dev-shm-usage",
        f"--window-size={width},{height}",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
    ):  # WebGL on the CPU
        options.add_argument(arg)
    return webdriver.Chrome(options=options, service=webdriver.ChromeService(CHROMEDRIVER))


def highlighted_pixels(png: np.ndarray) -> int:
    """Pixels of the answer's highlight colour (inference.figure.HIGHLIGHT, drawn flat)."""
    diff = np.abs(png[..., :3].astype(int) - np.array([255, 63, 25])).max(-1)
    return int((diff <= 12).sum())


def screenshot(driver) -> np.ndarray:
    import cv2

    data = np.frombuffer(driver.get_screenshot_as_png(), np.uint8)
    return cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def wait_for(condition, timeout: float = 60.0, step: float = 0.25) -> bool:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if condition():
            return True
        time.sleep(step)
    return False


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def project(points: np.ndarray, view, width: int, height: int) -> np.ndarray:
    """[N,3] world points -> [N,2] pixel coordinates (NaN behind the camera) of a three.js perspective
    camera at view.position looking at view.look_at with view.up and vertical fov view.fov (radians),
    drawing a width x height canvas."""
    back = view.position - view.look_at
    z = back / np.linalg.norm(back)
    x = np.cross(view.up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    d = points - view.position
    xc, yc, zc = d @ x, d @ y, d @ z
    f = 1.0 / np.tan(view.fov / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (f * height / width * xc / -zc + 1) / 2 * width
        v = (1 - f * yc / -zc) / 2 * height
    uv = np.stack([u, v], axis=1)
    uv[zc >= 0] = np.nan
    return uv


@pytest.mark.slow
def test_liftgs_view_as_a_user_starts_it_highlights_the_answers_points(
    labeled_store, trained_run, stub_bundles
):
    """`liftgs-view STORE --ckpt RUN --clip BUNDLE --port P` started as the README says; headless Chromium
    opens it at the viewer's own initial camera (passed as viser's initialCamera URL parameters, so the
    test knows the client's camera), waits until the scene is drawn and stops changing (no fixed sleep),
    asks a query in the Query tab, and the highlighted pixels must be where the answer's points project:
    at least 90% of the highlight within 8 px of a projected answer point (little else is highlighted)
    and at least 60% of the answer's in-view points with highlight within 8 px (the rest hidden behind
    nearer points). LIFTGS_VIEWER_DEMO=DIR: the store and run of `make demo --out DIR`;
    LIFTGS_VIEWER_SCREENSHOT=PATH saves the page (the README's picture)."""
    from urllib.parse import urlencode

    from scipy.spatial import cKDTree
    from selenium.webdriver.common.by import By

    import liftgs
    from liftgs.viewer.scene import SceneData, initial_view

    demo = os.environ.get("LIFTGS_VIEWER_DEMO")
    if demo:
        root = Path(demo) if Path(demo).is_absolute() else ROOT / demo
        store_path, run, clip, query = (
            root / "store.zarr",
            root / "run",
            root / "bundles" / "clip",
            "the yellow lamp",
        )
    else:
        store_path, run, clip = labeled_store.root, trained_run, stub_bundles["clip"]
        query = "the red box"
    store = Store.open(store_path, read_only=True)
    scene = store.scenes()[0]
    data = SceneData(store.scene(scene))  # as the viewer builds it: the same displayed sample
    model = liftgs.load(run, clip=clip, device="cpu")
    answer = model.ask(model.encode(liftgs.store_cloud(store, scene)), [query])[0]
    assert answer.mask.any(), "the query's answer is empty: nothing to look for"
    shown = answer.mask[data.shown]
    view = initial_view(data)
    port = free_port()
    command = [
        Path(sys.executable).parent / "liftgs-view",
        str(store_path),
        "--ckpt",
        str(run),
        "--clip",
        str(clip),
    ]
    server = subprocess.Popen(
        [*map(str, command), "--port", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    driver = None
    try:
        lines = []
        for line in server.stdout:  # the CLI says where it serves once the page is up
            lines.append(line)
            if "serving" in line:
                break
        assert f"serving {store_path} at http://127.0.0.1:{port}" in "".join(lines), lines
        driver = headless_chromium()
        params = {
            "initialCameraPosition": ",".join(f"{v:.6f}" for v in view.position),
            "initialCameraLookAt": ",".join(f"{v:.6f}" for v in view.look_at),
            "initialCameraUp": ",".join(f"{v:.6f}" for v in view.up),
            "initialCameraFov": f"{view.fov:.6f}",
        }
        driver.get(f"http://127.0.0.1:{port}/?{urlencode(params)}")
        cameras = driver.find_elements(By.XPATH, "//label[normalize-space()='Cameras']/following::input[1]")
        assert wait_for(lambda: bool(cameras) or bool(driver.find_elements(By.XPATH, "//*[@role='tab']")), 30)

        def settled() -> bool:  # the cloud is drawn and two screenshots a moment apart agree
            first = screenshot(driver)
            time.sleep(0.5)
            second = screenshot(driver)
            drawn = first[:, : int(first.shape[1] * 0.65)].std() > 20
            return drawn and np.abs(first.astype(int) - second.astype(int)).max(-1).mean() < 0.5

        assert wait_for(settled, timeout=90), "the scene was never drawn"
        for box in driver.find_elements(By.XPATH, "//label[normalize-space()='Cameras']/following::input[1]"):
            box.click()  # the frustums and the frame image would cover the cloud
        for close in driver.find_elements(By.CSS_SELECTOR, "button[class*='Notification-close']"):
            close.click()
        driver.find_element(By.XPATH, "//*[@role='tab' and normalize-space()='Query']").click()
        box = driver.find_element(By.XPATH, "//label[normalize-space()='Query']/following::input[1]")
        box.clear()
        box.send_keys(query)
        driver.find_element(By.XPATH, "//button[normalize-space()='Ask']").click()
        assert wait_for(lambda: highlighted_pixels(screenshot(driver)) > 50, timeout=60), "no highlight drawn"
        assert wait_for(settled, timeout=30)
        page = screenshot(driver)
        height, width = page.shape[:2]
        # the highlight exactly (flat-shaded points); the answer's box is drawn one level off (255, 64, 26)
        diff = np.abs(page[..., :3].astype(int) - np.array([255, 63, 25])).max(-1)
        lit = np.argwhere(diff == 0)[:, ::-1].astype(float)  # (x, y) of highlighted pixels
        uv = project(data.xyz[data.shown][shown], view, width, height)
        inside = (
            np.isfinite(uv).all(1)
            & (uv[:, 0] >= 0)
            & (uv[:, 0] < width)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] < height)
        )
        assert inside.sum() >= 10, "the answer's points are not in the initial view"
        near_answer = cKDTree(uv[inside]).query(lit, distance_upper_bound=8)[0] < np.inf
        covered = cKDTree(lit).query(uv[inside], distance_upper_bound=8)[0] < np.inf
        assert near_answer.mean() >= 0.9, f"{near_answer.mean():.2f} of the highlight is near the answer"
        assert covered.mean() >= 0.6, f"{covered.mean():.2f} of the answer's points are highlighted"
        out = os.environ.get("LIFTGS_VIEWER_SCREENSHOT")
        if out:
            driver.save_screenshot(str(ROOT / out if not Path(out).is_absolute() else out))
    finally:
        if driver is not None:
            driver.quit()
        server.terminate()
        server.wait(timeout=30)


@pytest.mark.slow
def test_the_gaussians_file_renders_in_the_browser(labeled_store, trained_run, stub_bundles, tmp_path):
    """The splats of a --gaussians file drawn by the page in headless Chromium: the canvas with them
    differs from the one with the points (LIFTGS_VIEWER_DEMO=DIR: the demo's first room, and with
    LIFTGS_GAUSSIANS_SCREENSHOT=PATH the README's picture of it)."""
    import liftgs
    from liftgs.viewer.app import Viewer, ViewerOptions

    demo = os.environ.get("LIFTGS_VIEWER_DEMO")
    root = (Path(demo) if Path(demo).is_absolute() else ROOT / demo) if demo else None
    run, clip = (root / "run", root / "bundles" / "clip") if root else (trained_run, stub_bundles["clip"])
    store = Store.open(root / "store.zarr" if root else labeled_store.root, read_only=True)
    scene = store.scenes()[0]
    model = liftgs.load(run, clip=clip, device="cpu")
    path = model.write_gaussians(model.encode(liftgs.store_cloud(store, scene)), tmp_path / "g.ply")
    app = Viewer(store, scene, options=ViewerOptions(port=0), gaussians=path)
    app.camera_toggle.value = False
    driver = headless_chromium()
    try:
        driver.get(app.url)
        assert wait_for(lambda: len(app.server.get_clients()) > 0), "the page never connected"

        def canvas() -> np.ndarray:
            shot = screenshot(driver)
            return shot[:, : int(shot.shape[1] * 0.7)]

        assert wait_for(lambda: canvas().std() > 20, timeout=60), "the splats were never drawn"
        from selenium.webdriver.common.by import By

        for close in driver.find_elements(By.CSS_SELECTOR, "button[class*='Notification-close']"):
            close.click()  # the "software WebGL" notice over the view
        time.sleep(1.0)  # the last splats sort and blend
        splats = canvas()
        out = os.environ.get("LIFTGS_GAUSSIANS_SCREENSHOT")
        if out:
            driver.save_screenshot(str(ROOT / out if not Path(out).is_absolute() else out))
        app.show_gaussians(False)
        assert wait_for(lambda: np.abs(canvas().astype(int) - splats.astype(int)).max(-1).mean() > 5, 30), (
            "the page looks the same with points as with splats"
        )
    finally:
        driver.quit()
        app.close()


def test_run_curves_and_previews_are_read_from_the_run_folder(trained_run, tmp_path):
    import csv

    from liftgs.viewer.runs import RunFolderError, preview_images, read_scalars

    curves = read_scalars(trained_run)
    with (trained_run / "scalars.csv").open() as f:
        rows = list(csv.DictReader(f))
    np.testing.assert_array_equal(curves.steps, [float(r["step"]) for r in rows])
    assert "total" in curves.columns
    np.testing.assert_allclose(curves.columns["total"], [float(r["total"]) for r in rows])
    assert preview_images(tmp_path) == []
    (tmp_path / "previews").mkdir()
    for name in ("step_000020.png", "step_000001.png"):
        (tmp_path / "previews" / name).write_bytes(b"")
    assert [p.name for p in preview_images(tmp_path)] == ["step_000001.png", "step_000020.png"]
    with pytest.raises(RunFolderError, match=r"scalars\.csv"):
        read_scalars(tmp_path)
