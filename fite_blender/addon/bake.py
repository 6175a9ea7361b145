"""Bake a live avatar object to files that play back without fite_core.

For every frame of a range: set the frame (the live handler poses the avatar), read the
object's vertices (object space = body space) and normals. At the end: one PC2 point cache
(:func:`fite_core.geometry.pointcache.write_pc2`) driving a Mesh Cache modifier on a copy
of the object, which has no handler; optionally one PLY per frame (points + normals) and an
Alembic file of the baked copy.

A :class:`BakeJob` bakes one frame per :meth:`BakeJob.step`, so the modal operator keeps
Blender responsive and Esc can cancel between frames; background mode loops directly.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import bpy
import numpy as np

from .avatar_object import (
    MODE_PROP,
    NORMAL_ATTR,
    RUN_PROP,
    UID_PROP,
    add_points_modifier,
    is_avatar_object,
)


def write_pc2(path: str | Path, frames: np.ndarray, start: float = 0.0,
              sample_rate: float = 1.0) -> str:
    """Write a PC2 point cache ``[T, N, 3]``; returns which writer was used."""
    from fite_core.geometry.pointcache import write_pc2 as core_write

    core_write(path, frames, start=start, sample_rate=sample_rate)
    return "fite_core.geometry.pointcache"


def write_ply_points(path: str | Path, points: np.ndarray, normals: np.ndarray | None) -> None:
    """A binary PLY of points ``[N,3]`` (+ normals)."""
    from fite_core.geometry.ply import write_ply

    write_ply(path, points, normals=normals)


@dataclasses.dataclass
class BakeSettings:
    """What to bake: frames ``frame_start..frame_end`` (inclusive) into ``directory``."""

    frame_start: int
    frame_end: int
    directory: str
    name: str = "FITE Baked"
    ply: bool = False
    alembic: bool = False


@dataclasses.dataclass
class BakeResult:
    baked_object: str
    pc2: str
    frames: int
    points: int
    writer: str
    ply_dir: str = ""
    alembic: str = ""


def _read_geometry(obj: Any) -> tuple[np.ndarray, np.ndarray | None]:
    mesh = obj.data
    n = len(mesh.vertices)
    co = np.empty(n * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    attr = mesh.attributes.get(NORMAL_ATTR)
    nrm = None
    if attr is not None:
        nrm = np.empty(n * 3, np.float32)
        attr.data.foreach_get("vector", nrm)
        nrm = nrm.reshape(n, 3)
    return co.reshape(n, 3), nrm


class BakeJob:
    """Bake ``obj`` frame by frame; :meth:`step` -> True once every frame is done."""

    def __init__(self, context: Any, obj: Any, settings: BakeSettings) -> None:
        if not is_avatar_object(obj):
            raise ValueError(f"{getattr(obj, 'name', obj)!r} is not a FITE avatar object")
        if settings.frame_end < settings.frame_start:
            raise ValueError(f"empty frame range {settings.frame_start}..{settings.frame_end}")
        self.scene = context.scene
        self.collection = context.collection
        self.obj = obj
        self.settings = settings
        self.frames = list(range(settings.frame_start, settings.frame_end + 1))
        self.done = 0
        self.positions: list[np.ndarray] = []
        self.normals: list[np.ndarray | None] = []
        self.frame_before = self.scene.frame_current
        self.directory = Path(bpy.path.abspath(settings.directory))
        self.directory.mkdir(parents=True, exist_ok=True)
        stem = bpy.path.clean_name(settings.name)
        self.pc2_path = self.directory / f"{stem}.pc2"
        self.ply_dir = self.directory / f"{stem}_ply"

    @property
    def total(self) -> int:
        return len(self.frames)

    def step(self) -> bool:
        if self.done >= self.total:
            return True
        frame = self.frames[self.done]
        self.scene.frame_set(frame)
        pts, nrm = _read_geometry(self.obj)
        self.positions.append(pts)
        self.normals.append(nrm)
        if self.settings.ply:
            write_ply_points(self.ply_dir / f"{frame:06d}.ply", pts, nrm)
        self.done += 1
        return self.done >= self.total

    def cancel(self) -> None:
        self.scene.frame_set(self.frame_before)

    def finish(self) -> BakeResult:
        """Write the PC2, make the baked copy with its Mesh Cache modifier, export Alembic."""
        frames = np.stack(self.positions)
        writer = write_pc2(self.pc2_path, frames, start=float(self.settings.frame_start),
                           sample_rate=1.0)
        baked = self._baked_copy()
        abc = ""
        if self.settings.alembic:
            abc = str(self.directory / f"{bpy.path.clean_name(self.settings.name)}.abc")
            export_alembic(baked, abc, self.settings.frame_start, self.settings.frame_end)
        self.scene.frame_set(self.frame_before)
        return BakeResult(baked.name, str(self.pc2_path), len(frames), frames.shape[1], writer,
                          str(self.ply_dir) if self.settings.ply else "", abc)

    def run(self) -> BakeResult:
        while not self.step():
            pass
        return self.finish()

    def _baked_copy(self) -> Any:
        src = self.obj
        mesh = src.data.copy()
        mesh.name = self.settings.name
        first_nrm = self.normals[0]
        mesh.vertices.foreach_set("co", self.positions[0].reshape(-1))
        if first_nrm is not None and mesh.attributes.get(NORMAL_ATTR) is not None:
            mesh.attributes[NORMAL_ATTR].data.foreach_set("vector", first_nrm.reshape(-1))
        mesh.update()
        obj = bpy.data.objects.new(self.settings.name, mesh)
        self.collection.objects.link(obj)
        obj.parent = src.parent
        obj.matrix_parent_inverse = src.matrix_parent_inverse.copy()
        obj.matrix_basis = src.matrix_basis.copy()
        obj["fite_baked"] = True
        obj["fite_baked_from"] = str(src.get(RUN_PROP, ""))
        mod = obj.modifiers.new("FITE Cache", "MESH_CACHE")
        mod.cache_format = "PC2"
        mod.filepath = str(self.pc2_path)
        mod.time_mode = "FRAME"
        mod.play_mode = "SCENE"
        mod.frame_start = float(self.settings.frame_start)
        mod.frame_scale = 1.0
        mod.interpolation = "NONE"
        mod.deform_mode = "OVERWRITE"
        mod.forward_axis = "POS_Y"
        mod.up_axis = "POS_Z"
        if str(src.get(MODE_PROP, "POINTS")) == "POINTS":
            add_points_modifier(obj)
        assert UID_PROP not in obj  # no live handler touches the baked copy
        return obj


def export_alembic(obj: Any, path: str, frame_start: int, frame_end: int) -> None:
    """Export ``obj`` alone (its evaluated, cached geometry) to an Alembic file."""
    view_layer = bpy.context.view_layer
    selected = [o for o in view_layer.objects if o.select_get()]
    active = view_layer.objects.active
    for o in selected:
        o.select_set(False)
    obj.select_set(True)
    view_layer.objects.active = obj
    try:
        bpy.ops.wm.alembic_export(filepath=path, start=frame_start, end=frame_end,
                                  selected=True, export_hair=False, export_particles=False)
    finally:
        obj.select_set(False)
        for o in selected:
            o.select_set(True)
        view_layer.objects.active = active
