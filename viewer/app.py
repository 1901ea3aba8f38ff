"""The viewer's page (viser: a Python server, a three.js client in the browser): a scene picker and
colourings of the fused cloud, the labeled frames as cameras, a frame's Semantics overlay and segment
table, text queries answered by a run's model, and a run's loss curves and previews. Read-only on the
store: it is opened with Store.open(read_only=True) and read through SceneReader."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import viser
import viser.uplot

from liftgs.inference.figure import HIGHLIGHT
from liftgs.schemas.ply import read_gaussian_ply
from liftgs.schemas.store import Store
from liftgs.viewer.colours import semantics_overlay
from liftgs.viewer.queries import QueryEngine, ViewerAnswer
from liftgs.viewer.runs import preview_images, read_scalars
from liftgs.viewer.scene import SceneData, initial_view, rotation_to_wxyz, thumbnail, vertical_fov
from liftgs.viewer.vocabulary import Vocabulary, caption_vocabulary, describe_segments

MAX_SEGMENT_ROWS = 40  # rows of the frame panel's segment table (largest segments first)
MAX_CAPTIONS = 30  # captions listed in the scene panel and offered as queries (most frequent first)
NO_CAPTION = "(pick a caption)"
FRUSTUM_SCALE = 0.04  # drawn camera size, as a fraction of the cloud's bounding-box diagonal
BOX_EDGES = [(0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7)]


@dataclass(frozen=True)
class ViewerOptions:
    """host/port the server binds (loopback by default), displayed points per scene, point size (m)."""

    host: str = "127.0.0.1"
    port: int = 8080
    max_points: int = 200_000
    point_size: float = 0.02


def box_segments(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """[12,2,3] float32 the edges of the axis-aligned box lo..hi (metres)."""
    corners = np.array([[(hi if (k >> a) & 1 else lo)[a] for a in range(3)] for k in range(8)], np.float32)
    return np.stack([corners[[i, j]] for i, j in BOX_EDGES])


class Viewer:
    """One viser server over one store. Public methods are what the GUI calls and what tests drive:
    show_scene, set_colouring, show_frame, ask, ask_caption, show_answer, show_gaussians. `point_colours`
    is the cloud as shown; `captions` the shown scene's caption vocabulary (captioned labels only);
    `gaussians` a 3DGS PLY file (liftgs-query --gaussians, or any tool's) drawn as splats in the scene's
    frame, in place of the point cloud while its checkbox is on."""

    def __init__(
        self,
        store: Store,
        scene: str | None = None,
        engine: QueryEngine | None = None,
        vocabulary: Vocabulary | None = None,
        run: Path | None = None,
        options: ViewerOptions = ViewerOptions(),
        gaussians: Path | None = None,
    ):
        self.store = store
        self.gaussian_cloud = read_gaussian_ply(gaussians) if gaussians is not None else None
        self.gaussians_file = gaussians
        self.engine, self.vocabulary, self.options = engine, vocabulary, options
        self.scenes = store.scenes()
        if not self.scenes:
            raise ValueError(f"{store.root}: the store has no committed scene to show")
        if scene is not None and scene not in self.scenes:
            raise ValueError(f"{store.root}: no scene {scene!r} (scenes: {', '.join(self.scenes)})")
        self._lock = threading.RLock()
        self._data: dict[str, SceneData] = {}
        self.answers: list[ViewerAnswer] = []
        self.answer: ViewerAnswer | None = None
        self.colouring = "rgb"
        self.frame_row = 0
        self.captions: list[tuple[str, int]] = []
        self.point_colours = np.zeros((0, 3), np.uint8)
        self._box: viser.LineSegmentsHandle | None = None
        self._cameras: list[viser.CameraFrustumHandle] = []
        self._splats: viser.GaussianSplatHandle | None = None
        self.server = viser.ViserServer(host=options.host, port=options.port, verbose=False)
        self.url = f"http://{options.host}:{self.server.get_port()}"
        self._build_gui(run)
        self.show_scene(scene or self.scenes[0])
        if self.gaussian_cloud is not None:
            self.show_gaussians(True)

    # ---- state -------------------------------------------------------------------------------------
    @property
    def data(self) -> SceneData:
        return self._data[self.scene]

    def _scene_data(self, name: str) -> SceneData:
        if name not in self._data:
            emb = self.vocabulary.embeddings if self.vocabulary else None
            self._data[name] = SceneData(self.store.scene(name), self.options.max_points, emb)
        return self._data[name]

    # ---- GUI ---------------------------------------------------------------------------------------
    def _build_gui(self, run: Path | None) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large")
        tabs = gui.add_tab_group()
        with tabs.add_tab("Scene"):
            self.scene_picker = gui.add_dropdown("Scene", self.scenes, initial_value=self.scenes[0])
            self.colour_picker = gui.add_dropdown("Colour by", ["rgb"], initial_value="rgb")
            self.size_slider = gui.add_slider(
                "Point size", 0.005, 0.1, 0.005, initial_value=self.options.point_size
            )
            self.camera_toggle = gui.add_checkbox("Cameras", initial_value=True)
            if self.gaussian_cloud is not None:
                label = f"Gaussians ({len(self.gaussian_cloud.means):,})"
                self.gaussian_toggle = gui.add_checkbox(label, initial_value=True)
                self.gaussian_toggle.on_update(
                    lambda _: self.show_gaussians(bool(self.gaussian_toggle.value))
                )
            self.scene_info = gui.add_markdown("")
            self.caption_info = gui.add_markdown("")
        with tabs.add_tab("Frame"):
            self.frame_slider = gui.add_slider("Frame", 0, 1, 1, initial_value=0)
            self.frame_image = gui.add_image(np.zeros((4, 4, 3), np.uint8), label="Semantics")
            self.segment_table = gui.add_markdown("")
        if self.engine is not None:
            with tabs.add_tab("Query"):
                self.query_text = gui.add_text("Query", initial_value="")
                self.ask_button = gui.add_button("Ask")
                self.answer_info = gui.add_markdown("")
                self.answer_picker = gui.add_dropdown("Answers", ["(none)"], initial_value="(none)")
                self.caption_picker = gui.add_dropdown(
                    "From captions", [NO_CAPTION], initial_value=NO_CAPTION
                )
            self.ask_button.on_click(lambda _: self.ask(self.query_text.value))
            self.caption_picker.on_update(lambda _: self.ask_caption(self.caption_picker.value))
            self.answer_picker.on_update(lambda _: self._pick_answer())
        if run is not None:
            with tabs.add_tab("Run"):
                self._build_run_panel(run)
        self.scene_picker.on_update(lambda _: self.show_scene(self.scene_picker.value))
        self.colour_picker.on_update(lambda _: self.set_colouring(self.colour_picker.value))
        self.size_slider.on_update(lambda _: self._draw_cloud())
        self.camera_toggle.on_update(lambda _: (self._draw_cameras(), self.show_frame(self.frame_row)))
        self.frame_slider.on_update(lambda _: self.show_frame(int(self.frame_slider.value)))

    def _build_run_panel(self, run: Path) -> None:
        gui = self.server.gui
        curves = read_scalars(run)
        losses = [c for c in curves.columns if c != "lr"]
        gui.add_markdown(f"**{run}**: {len(curves.steps)} logged steps")
        gui.add_uplot(
            (curves.steps, *(curves.columns[c] for c in losses)),
            (viser.uplot.Series(label="step"), *(viser.uplot.Series(label=c, width=1.5) for c in losses)),
            title="losses",
            aspect=1.3,
        )
        self.previews = preview_images(run)
        if self.previews:
            names = [p.name for p in self.previews]
            picker = gui.add_dropdown("Preview", names, initial_value=names[-1])
            image = gui.add_image(self._read_png(self.previews[-1]), label="preview")

            def show(_: object) -> None:
                image.image = self._read_png(self.previews[names.index(picker.value)])

            picker.on_update(show)

    @staticmethod
    def _read_png(path: Path) -> np.ndarray:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        return np.zeros((4, 4, 3), np.uint8) if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    # ---- scene -------------------------------------------------------------------------------------
    def show_scene(self, name: str) -> None:
        """Load (once) and show scene `name`: its cloud, cameras, first frame; answers of other scenes
        stay in the list but are not drawn."""
        with self._lock:
            self.scene = name
            data = self._scene_data(name)
            if self.scene_picker.value != name:
                self.scene_picker.value = name
            options = data.available() or ["rgb"]
            self.colour_picker.options = options
            self.colouring = self.colouring if self.colouring in options else "rgb"
            self.colour_picker.value = self.colouring
            self.answer = None
            self.scene_info.content = (
                f"**{name}**: {len(data.xyz):,} fused points, {len(data.shown):,} shown "
                f"(at most {self.options.max_points:,}), {data.reader.num_frames} labeled frames, "
                f"{data.reader.num_chunks} chunks"
            )
            self._show_captions(data)
            self._draw_cloud()
            self._draw_cameras()
            self._place_camera()
            frames = max(data.reader.num_frames, 1)
            self.frame_slider.max = max(frames - 1, 1)
            self.frame_slider.disabled = frames < 2
            self.show_frame(0)

    def _show_captions(self, data: SceneData) -> None:
        """The scene's caption vocabulary in the scene panel and as one-click queries."""
        self.captions = caption_vocabulary(data.reader)
        top = self.captions[:MAX_CAPTIONS]
        if not top:
            self.caption_info.content = (
                "" if data.reader.has_captions else "(no captions: liftgs-label --captioner)"
            )
        else:
            lines = [f"**captions** ({len(self.captions)} distinct, the {len(top)} most frequent):", ""]
            lines += [f"- {text} ({count})" for text, count in top]
            self.caption_info.content = "\n".join(lines)
        if self.engine is not None:
            self.caption_picker.options = [NO_CAPTION, *(text for text, _ in top)]
            self.caption_picker.value = NO_CAPTION

    def ask_caption(self, caption: str) -> ViewerAnswer | None:
        """A caption of the scene's vocabulary asked as a query (the Query tab's "From captions")."""
        if caption == NO_CAPTION or not caption:
            return None
        self.query_text.value = caption
        return self.ask(caption)

    def set_colouring(self, colouring: str) -> None:
        """Colour the cloud by one of the scene's available colourings (viewer.scene.COLOURINGS)."""
        with self._lock:
            if colouring not in self.data.available():
                raise ValueError(f"scene {self.scene!r} has no {colouring!r} colouring")
            self.colouring = colouring
            if self.colour_picker.value != colouring:
                self.colour_picker.value = colouring
            self._draw_cloud()

    def _draw_cloud(self) -> None:
        data = self.data
        colours = data.colours(self.colouring) if len(data.shown) else np.zeros((0, 3), np.uint8)
        scene = self.server.scene
        if self.answer is not None and self.answer.scene == self.scene:
            hit = self.answer.mask[data.shown]
            colours = np.where(hit[:, None], (HIGHLIGHT * 255).astype(np.uint8), colours // 3)
        if self._box is not None:
            self._box.remove()
            self._box = None
        if self.answer is not None and self.answer.scene == self.scene and self.answer.box_min is not None:
            edges = box_segments(self.answer.box_min, self.answer.box_max)
            self._box = scene.add_line_segments("/answer/box", edges, (255, 64, 26), thickness=0.01)
        self.point_colours = colours.astype(np.uint8)
        scene.add_point_cloud(
            "/cloud",
            data.xyz[data.shown],
            self.point_colours,
            point_size=float(self.size_slider.value),
            point_shape="rounded",
            point_shading="flat",
            visible=self._splats is None or not self._splats.visible,
        )

    def show_gaussians(self, visible: bool) -> None:
        """Draw the --gaussians file's splats (once) and show them instead of the point cloud, or hide
        them and show the cloud again."""
        with self._lock:
            g = self.gaussian_cloud
            if g is None:
                raise ValueError("the viewer was started without a --gaussians file")
            if self._splats is None:
                self._splats = self.server.scene.add_gaussian_splats(
                    "/gaussians", g.means, g.covariances(), g.rgb, g.opacities[:, None]
                )
            self._splats.visible = visible
            self._draw_cloud()

    def _draw_cameras(self) -> None:
        """The shown scene's labeled frames as wireframe cameras (none when the Cameras box is off);
        the previous scene's are removed."""
        for handle in self._cameras:
            handle.remove()
        self._cameras = []
        if not self.camera_toggle.value:
            return
        scene = self.server.scene
        size = FRUSTUM_SCALE * self.data.scale()
        for cam in self.data.cameras:
            handle = scene.add_camera_frustum(
                f"/cameras/{cam.row:05d}",
                cam.fov,
                cam.aspect,
                scale=size,
                thickness=size / 40,
                wxyz=rotation_to_wxyz(cam.cam_to_world[:3, :3]),
                position=cam.cam_to_world[:3, 3],
            )
            handle.on_click(lambda _, row=cam.row: self.show_frame(row))
            self._cameras.append(handle)

    def _draw_selected_camera(self, row: int, thumbnail: np.ndarray) -> None:
        """The shown frame's camera, drawn orange with its image (the others are wireframes only, so
        images never hide the cloud)."""
        frame = self.data.reader.frame(row)
        h, w = frame.color.shape[:2]
        size = FRUSTUM_SCALE * self.data.scale()
        self.server.scene.add_camera_frustum(
            "/selected",
            vertical_fov(frame.K_color, h),
            w / h,
            scale=size,
            thickness=size / 30,
            color=(255, 110, 30),
            image=thumbnail,
            wxyz=rotation_to_wxyz(frame.cam_to_world[:3, :3]),
            position=frame.cam_to_world[:3, 3],
            visible=bool(self.camera_toggle.value),
        )

    def _place_camera(self) -> None:
        """The browser's initial view (viewer.scene.initial_view)."""
        view = initial_view(self.data)
        if view is None:
            return
        initial = self.server.initial_camera
        initial.position, initial.look_at, initial.up, initial.fov = (
            view.position,
            view.look_at,
            view.up,
            view.fov,
        )

    # ---- frames ------------------------------------------------------------------------------------
    def show_frame(self, row: int) -> None:
        """Frame panel: labeled frame `row`'s image with its Semantics overlay and its segment table."""
        with self._lock:
            reader = self.data.reader
            if not reader.has("labels") or not reader.num_frames:
                self.segment_table.content = "this scene has no labels part"
                return
            row = int(np.clip(row, 0, reader.num_frames - 1))
            self.frame_row = row
            if int(self.frame_slider.value) != row:
                self.frame_slider.value = row
            frame = reader.frame(row)
            overlay = semantics_overlay(frame.color, frame.semantics)
            self.frame_image.image = overlay
            self._draw_selected_camera(row, thumbnail(overlay))
            self.segment_table.content = self._segment_markdown(row, frame.frame_id)

    def _segment_markdown(self, row: int, frame_id: str) -> str:
        segments = self.data.reader.segments(row)
        order = np.argsort(-segments.area)[:MAX_SEGMENT_ROWS]
        words = describe_segments(segments.features[order], self.vocabulary) if self.vocabulary else None
        head = f"**frame {frame_id}** (row {row}): {len(segments.area)} segments"
        if len(order) < len(segments.area):
            head += f", the {len(order)} largest listed"
        captions = segments.captions
        cols = (
            "| seg | area | pred IoU | stability |"
            + (" nearest category | nearest colour |" if words else "")
            + (" caption |" if captions is not None else "")
        )
        lines = [head, "", cols, "|" + "---|" * (cols.count("|") - 1)]
        for k, s in enumerate(order):
            iou, stability = segments.pred_iou[s], segments.stability[s]
            line = f"| {s} | {int(segments.area[s])} | {iou:.2f} | {stability:.2f} |"
            if words:
                (cat, cs), (col, cc) = words[k]["category"], words[k]["colour"]
                line += f" {cat} ({cs:.2f}) | {col} ({cc:.2f}) |"
            if captions is not None:
                line += f" {captions[s].replace('|', '/')} |"
            lines.append(line)
        if not words:
            lines += ["", "(pass --clip BUNDLE to see each segment's nearest words)"]
        return "\n".join(lines)

    # ---- queries -----------------------------------------------------------------------------------
    def ask(self, query: str) -> ViewerAnswer | None:
        """Answer `query` on the shown scene, keep it in the answers list and highlight it."""
        query = query.strip()
        if self.engine is None or not query:
            return None
        with self._lock:
            data = self.data
            answer = self.engine.answer(self.scene, data.xyz, data.rgb, query)
            self.answers.append(answer)
            labels = [f"{k}: {a.query} ({a.scene})" for k, a in enumerate(self.answers)]
            self.answer_picker.options = labels
            self.answer_picker.value = labels[-1]
            self.show_answer(len(self.answers) - 1)
            return answer

    def _pick_answer(self) -> None:
        value = self.answer_picker.value
        if value != "(none)":
            self.show_answer(int(value.split(":", 1)[0]))

    def show_answer(self, k: int) -> None:
        """Highlight answer k (switching to its scene when needed) and describe it."""
        with self._lock:
            answer = self.answers[k]
            if answer.scene != self.scene:
                self.show_scene(answer.scene)
            self.answer = answer
            box = "empty mask"
            if answer.box_min is not None:
                lo, hi = (np.round(v.astype(np.float64), 2) + 0.0 for v in (answer.box_min, answer.box_max))
                box = f"box {lo.tolist()} - {hi.tolist()} m"
            encode = f" (+ {answer.encode_s:.2f} s encoding the scene once)" if answer.encode_s else ""
            self.answer_info.content = (
                f"**{answer.query}**: score {answer.score:.3f}, {int(answer.mask.sum()):,} points, {box}; "
                f"answered in {answer.seconds:.3f} s{encode}"
            )
            self._draw_cloud()

    def close(self) -> None:
        self.server.stop()


def serve_forever(viewer: Viewer) -> None:
    """Block until interrupted (Ctrl-C), then stop the server."""
    try:
        while True:
            time.sleep(1.0)
    finally:
        viewer.close()
