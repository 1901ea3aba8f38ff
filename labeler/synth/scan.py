"""Write a synthetic room as a ScanNet SensReader export, with its ground-truth table and mesh."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from liftgs.labeler.synth.refer import REFER_FILE, referring_expressions
from liftgs.labeler.synth.render import RoomRenderer
from liftgs.labeler.synth.room import Room, make_room, style_categories, trajectory
from liftgs.labeler.synth.style import RoomStyle, room_style

GT_FILE = "liftgs_gt.json"
MESH_FILE = "mesh.ply"


@dataclass(frozen=True)
class SynthOptions:
    frames: int = 24
    width: int = 640  # colour resolution
    height: int = 480
    depth_width: int = 320  # depth (and 2D ground truth) resolution, as ScanNet's smaller depth
    depth_height: int = 240
    objects: int = 6
    hfov_deg: float = 70.0
    depth_noise: float = 0.0  # sigma in metres at 1 m; grows with z^2 (structured-light sensors)
    holes: float = 0.0  # fraction of depth pixels dropped, in blobs
    jpeg_quality: int = 95
    style: str = "basic"  # labeler.synth.style: the rooms' look; its sensor faults add to the above


def style_options(style: RoomStyle, frames: int, width: int, height: int, objects: int) -> SynthOptions:
    """Options for scans of `style` at a colour resolution, depth at the style's share of it."""
    return SynthOptions(
        frames=frames,
        width=width,
        height=height,
        depth_width=round(width * style.depth_scale),
        depth_height=round(height * style.depth_scale),
        objects=objects,
        style=style.name,
    )


def scene_name(index: int) -> str:
    """The scene (folder) name of synthetic room `index`, ScanNet-style."""
    return f"synth{index:04d}_00"


def intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """[3,3] pinhole intrinsics with square pixels and the principal point at the image centre."""
    f = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def _degrade_depth(depth: np.ndarray, noise: float, holes: float, rng: np.random.Generator) -> np.ndarray:
    """depth [h,w] metres with z^2-growing Gaussian noise (`noise` m at 1 m) and a `holes` share of its
    pixels dropped (0) in elliptic blobs."""
    out = depth.copy()
    if noise > 0:
        out += (rng.standard_normal(out.shape) * noise * out**2).astype(np.float32)
    if holes > 0:
        h, w = out.shape
        mask = np.zeros((h, w), np.uint8)
        target = holes * h * w
        while mask.sum() < target:
            c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            axes = (int(rng.integers(2, max(3, w // 20))), int(rng.integers(2, max(3, h // 20))))
            cv2.ellipse(mask, c, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        out[mask > 0] = 0.0
    out[out < 0] = 0.0
    return out


def _write_matrix(path: Path, m: np.ndarray) -> None:
    path.write_text("\n".join(" ".join(f"{v:.9g}" for v in row) for row in m) + "\n")


def _written_pose(pose: np.ndarray, style: RoomStyle, rng: np.random.Generator) -> np.ndarray:
    """The pose a scan records for a frame rendered at `pose` [4,4]: -inf for lost tracking (as ScanNet
    writes it), else off by the style's pose jitter (a translation of sigma metres per axis, a rotation
    of sigma degrees about a random axis)."""
    if style.lost_frames > 0 and rng.random() < style.lost_frames:
        return np.full((4, 4), -np.inf)
    metres, degrees = style.pose_jitter
    if metres == 0 and degrees == 0:
        return pose
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    turn = Rotation.from_rotvec(np.radians(rng.normal(0.0, degrees)) * axis).as_matrix()
    out = pose.copy()
    out[:3, :3] = turn @ pose[:3, :3]
    out[:3, 3] += rng.normal(0.0, metres, 3)
    return out


def write_synthetic_scan(out_dir: Path, seed: int, opts: SynthOptions) -> Path:
    """Render room `seed` in the options' style into `out_dir` (ScanNet export layout). Returns out_dir."""
    out_dir = Path(out_dir)
    style = room_style(opts.style)
    room = make_room(seed, opts.objects, style)
    renderer = RoomRenderer(room)
    rng = np.random.default_rng(seed + 104729)
    sensor = np.random.default_rng([seed, 2])  # the style's draws (field of view, poses): none for BASIC
    hfov = float(sensor.uniform(*style.hfov_deg)) if style.hfov_deg else opts.hfov_deg
    for sub in ("color", "depth", "pose", "intrinsic", "instance-filt", "label-filt"):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    K_color = intrinsics(opts.width, opts.height, hfov)
    K_depth = intrinsics(opts.depth_width, opts.depth_height, hfov)
    for name, K in (("intrinsic_color.txt", K_color), ("intrinsic_depth.txt", K_depth)):
        K4 = np.eye(4)
        K4[:3, :3] = K
        _write_matrix(out_dir / "intrinsic" / name, K4)
    for i, pose in enumerate(trajectory(room, opts.frames, seed)):
        _write_frame(out_dir, i, renderer, (K_color, K_depth), pose, opts, style, rng)
        _write_matrix(out_dir / "pose" / f"{i}.txt", _written_pose(pose, style, sensor))
    combined = o3d.geometry.TriangleMesh()
    for obj in room.objects:
        part = o3d.geometry.TriangleMesh(obj.mesh)
        part.paint_uniform_color(np.array(obj.rgb) / 255.0)
        combined += part
    o3d.io.write_triangle_mesh(str(out_dir / MESH_FILE), combined)
    gt = ground_truth_table(out_dir.name, seed, opts, room, style, hfov)
    (out_dir / GT_FILE).write_text(json.dumps(gt, indent=2))
    (out_dir / REFER_FILE).write_text(json.dumps(referring_expressions(gt), indent=1))
    return out_dir


def _write_frame(
    out_dir: Path,
    i: int,
    renderer: RoomRenderer,
    intrinsics_: tuple[np.ndarray, np.ndarray],
    pose: np.ndarray,
    opts: SynthOptions,
    style: RoomStyle,
    rng: np.random.Generator,
) -> None:
    """Frame i: colour (JPEG, 4:4:4) at the colour resolution, degraded depth (uint16 mm), instance and
    label maps at the depth resolution; intrinsics_ (K_color, K_depth) [3,3]; pose [4,4] camera to world."""
    K_color, K_depth = intrinsics_
    color_hits = renderer.cast(K_color, pose, opts.width, opts.height)
    depth_hits = renderer.cast(K_depth, pose, opts.depth_width, opts.depth_height)
    rgb = renderer.color(color_hits)
    jpeg = [
        cv2.IMWRITE_JPEG_QUALITY,
        opts.jpeg_quality,
        cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
        cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444,
    ]
    ok = cv2.imwrite(str(out_dir / "color" / f"{i}.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), jpeg)
    noise, holes = opts.depth_noise + style.depth_noise, opts.holes + style.holes
    depth = _degrade_depth(depth_hits.depth, noise, holes, rng)
    depth_mm = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
    ok &= cv2.imwrite(str(out_dir / "depth" / f"{i}.png"), depth_mm)
    instance, label = renderer.instance(depth_hits)
    ok &= cv2.imwrite(str(out_dir / "instance-filt" / f"{i}.png"), instance.astype(np.uint8))
    ok &= cv2.imwrite(str(out_dir / "label-filt" / f"{i}.png"), label.astype(np.uint16))
    if not ok:
        raise OSError(f"{out_dir}: could not write frame {i}")


def ground_truth_table(
    scene: str, seed: int, opts: SynthOptions, room: Room, style: RoomStyle, hfov: float
) -> dict:
    """The liftgs_gt.json table of a room: options, room size (and in other styles than basic its style,
    shape and field of view), categories, and every object's id, category, colour and 3D box."""
    basic = style.name == "basic"
    return {
        "scene": scene,
        "seed": seed,
        "options": opts.__dict__,
        "room": {
            "width": room.width,
            "depth": room.depth,
            "height": room.height,
            **({} if basic else {"style": style.name, "shape": room.shape, "hfov_deg": hfov}),
        },
        "categories": {str(k): v for k, v in style_categories(style).items()},
        "instances": [
            {
                "instance_id": o.instance_id,
                "category": o.category,
                "label_id": o.label_id,
                "color": o.color_name,
                "rgb": list(o.rgb),
                "box_min": o.box()[0].round(6).tolist(),
                "box_max": o.box()[1].round(6).tolist(),
                **({} if basic else {"support": o.support}),
            }
            for o in room.objects
            if o.instance_id > 0
        ],
    }


def read_ground_truth(scan_dir: Path) -> dict:
    """The ground-truth table a synthetic scan was written with."""
    path = Path(scan_dir) / GT_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path}: no ground-truth table (not a liftgs-synth scan)")
    return json.loads(path.read_text())
