"""CPU ray casting of a synthetic room (open3d RaycastingScene) to colour, depth and 2D ground truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from labeler.synth.room import Room

LIGHT = np.array([0.55, 0.4, 0.75]) / np.linalg.norm([0.55, 0.4, 0.75])
AMBIENT = 0.45


@dataclass(frozen=True)
class Hits:
    """Per-pixel ray-cast result at one resolution: depth [h,w] float32 metres (0 = miss), mesh index
    [h,w] int32 into room.objects (-1 = miss), shading [h,w] float32 in (0, 1]."""

    depth: np.ndarray
    mesh: np.ndarray
    shade: np.ndarray


class RoomRenderer:
    def __init__(self, room: Room):
        self.room = room
        self.scene = o3d.t.geometry.RaycastingScene()
        self.geometry_to_mesh: dict[int, int] = {}
        for i, obj in enumerate(room.objects):
            gid = self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(obj.mesh))
            self.geometry_to_mesh[int(gid)] = i

    def cast(self, K: np.ndarray, cam_to_world: np.ndarray, width: int, height: int) -> Hits:
        """Ray-cast through pixel centres. K: [3,3], cam_to_world: [4,4] OpenCV convention."""
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
        world_dirs = dirs.reshape(-1, 3) @ cam_to_world[:3, :3].T  # z-component 1 in camera: t_hit = z depth
        origins = np.broadcast_to(cam_to_world[:3, 3], world_dirs.shape)
        rays = o3d.core.Tensor(np.concatenate([origins, world_dirs], axis=1).astype(np.float32))
        result = self.scene.cast_rays(rays)
        t = result["t_hit"].numpy()
        gid = result["geometry_ids"].numpy().astype(np.int64)
        normals = result["primitive_normals"].numpy().astype(np.float64)
        hit = np.isfinite(t)
        lookup = np.full(max(self.geometry_to_mesh) + 2, -1, dtype=np.int32)
        for g, m in self.geometry_to_mesh.items():
            lookup[g] = m
        mesh = np.where(hit, lookup[np.clip(gid, 0, len(lookup) - 1)], -1).astype(np.int32)
        facing = np.sign(-(normals * world_dirs).sum(axis=1, keepdims=True))
        normals = normals * np.where(facing == 0, 1.0, facing)
        shade = AMBIENT + (1 - AMBIENT) * np.clip(normals @ LIGHT, 0.0, 1.0)
        depth = np.where(hit, t, 0.0).astype(np.float32)
        return Hits(
            depth.reshape(height, width),
            mesh.reshape(height, width),
            shade.reshape(height, width).astype(np.float32),
        )

    def color(self, hits: Hits) -> np.ndarray:
        """[h,w,3] uint8 RGB: albedo x shading, black where no surface was hit."""
        albedo = np.array([obj.rgb for obj in self.room.objects] + [(0, 0, 0)], dtype=np.float32)
        rgb = albedo[hits.mesh] * hits.shade[..., None]
        return np.clip(rgb + 0.5, 0, 255).astype(np.uint8)

    def instance(self, hits: Hits) -> tuple[np.ndarray, np.ndarray]:
        """(instance ids [h,w] int32, 0 = none; label ids [h,w] int32, 0 = none)."""
        inst = np.array([obj.instance_id for obj in self.room.objects] + [0], dtype=np.int32)
        label = np.array([obj.label_id for obj in self.room.objects] + [0], dtype=np.int32)
        return inst[hits.mesh], label[hits.mesh]
