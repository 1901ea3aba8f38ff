"""CPU ray casting of a synthetic room (open3d RaycastingScene) to colour, depth and 2D ground truth.

Shading: the BASIC style's one directional light without shadows; the other styles' point lights, each
occluded by a shadow ray, attenuated with distance and tinted, over an ambient term. Texture: a procedural
albedo modulation from the hit point's world position (floor planks, wall plaster, object stripes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from liftgs.labeler.synth.room import Room

LIGHT = np.array([0.55, 0.4, 0.75]) / np.linalg.norm([0.55, 0.4, 0.75])
AMBIENT = 0.45


@dataclass(frozen=True)
class Hits:
    """Per-pixel ray-cast result at one resolution: depth [h,w] float32 metres (0 = miss), mesh index
    [h,w] int32 into room.objects (-1 = miss), shading [h,w] float32 (> 0), hit points [h,w,3] float32
    world metres (for textures)."""

    depth: np.ndarray
    mesh: np.ndarray
    shade: np.ndarray
    points: np.ndarray | None = None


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
        depth = np.where(hit, t, 0.0).astype(np.float32)
        points = origins + world_dirs * np.where(hit, t, 0.0)[:, None]
        if self.room.lights:
            shade = self._point_lights(points, normals, hit)
        else:
            shade = AMBIENT + (1 - AMBIENT) * np.clip(normals @ LIGHT, 0.0, 1.0)
        return Hits(
            depth.reshape(height, width),
            mesh.reshape(height, width),
            shade.reshape(height, width).astype(np.float32),
            points.reshape(height, width, 3).astype(np.float32),
        )

    def _point_lights(self, points: np.ndarray, normals: np.ndarray, hit: np.ndarray) -> np.ndarray:
        """[P] shading at hit points [P,3] with unit normals [P,3] facing the camera: ambient plus each
        light's Lambert term where a shadow ray reaches it, falling off with distance."""
        style = self.room.style
        total = np.zeros(len(points))
        start = points + 1e-3 * normals
        for light in self.room.lights:
            to_light = light[None] - start
            dist = np.linalg.norm(to_light, axis=1)
            unit = to_light / np.maximum(dist, 1e-9)[:, None]
            rays = o3d.core.Tensor(np.concatenate([start, unit], axis=1).astype(np.float32))
            blocked = self.scene.cast_rays(rays)["t_hit"].numpy() < dist - 1e-2
            lit = hit & ~blocked
            total += np.where(lit, np.clip((normals * unit).sum(1), 0.0, 1.0) / (1.0 + 0.08 * dist**2), 0.0)
        return style.ambient + (1 - style.ambient) * 1.6 * total / len(self.room.lights)

    def color(self, hits: Hits) -> np.ndarray:
        """[h,w,3] uint8 RGB: albedo x texture x shading x light tint, black where no surface was hit."""
        albedo = np.array([obj.rgb for obj in self.room.objects] + [(0, 0, 0)], dtype=np.float32)
        rgb = albedo[hits.mesh] * hits.shade[..., None]
        style = self.room.style
        if style.texture > 0 and hits.points is not None:
            rgb *= self._texture(hits)[..., None]
        if style.light_tint != (1.0, 1.0, 1.0):
            rgb *= np.array(style.light_tint, np.float32)
        return np.clip(rgb + 0.5, 0, 255).astype(np.uint8)

    def _texture(self, hits: Hits) -> np.ndarray:
        """[h,w] albedo gain around 1: planks on the floor (a brightness per 18 cm board and a grain), a
        low-frequency plaster on walls and ceiling, faint stripes on objects."""
        x, y, z = (hits.points[..., i].astype(np.float64) for i in range(3))
        kinds = np.array([o.category for o in self.room.objects] + ["none"])[np.maximum(hits.mesh, 0)]
        hits_object = np.array([o.instance_id > 0 for o in self.room.objects] + [False])[hits.mesh]
        plank = np.floor(x / 0.18)
        board = np.sin(plank * 12.9898) * 43758.5453
        floor = 2 * (board - np.floor(board)) - 1 + 0.3 * np.sin(60 * y + 3 * plank)
        plaster = 0.5 * (
            np.sin(3.1 * x + 1.7 * z) * np.sin(2.3 * y - 2.9 * z) + np.sin(7.3 * (x + y + z)) * 0.4
        )
        stripes = 0.5 * np.sin(2 * np.pi * z / 0.07)
        pattern = np.where(kinds == "floor", floor, np.where(hits_object, stripes, plaster))
        return (1.0 + self.room.style.texture * np.clip(pattern, -1.0, 1.0)).astype(np.float32)

    def instance(self, hits: Hits) -> tuple[np.ndarray, np.ndarray]:
        """(instance ids [h,w] int32, 0 = none; label ids [h,w] int32, 0 = none)."""
        inst = np.array([obj.instance_id for obj in self.room.objects] + [0], dtype=np.int32)
        label = np.array([obj.label_id for obj in self.room.objects] + [0], dtype=np.int32)
        return inst[hits.mesh], label[hits.mesh]
