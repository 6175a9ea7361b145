"""Bake a live avatar object to files that play back without fite_core.

For every frame of a range: set the frame (the live handler poses the avatar), read the
object's vertices (object space = body space) and normals, and append them to a PC2 point
cache written frame by frame (:class:`fite_core.geometry.pointcache.PC2Writer`), and the
live avatar's frame cache is held to one frame while the bake runs, so memory stays flat
however long the range. At the end a copy of the object, with no handler, plays the
cache through a Mesh Cache modifier; optionally one PLY per frame (points + normals) and an
Alembic file of the baked copy.

Every bake gets its own name, taken by no object and no file in the folder (a second bake
of the same avatar is "FITE Avatar Baked.001" with its own ``FITE_Avatar_Baked_001.pc2``).
A :class:`BakeJob` bakes one frame per :meth:`BakeJob.step`, so the modal operator keeps
Blender responsive and Esc can cancel between frames: a cancelled bake keeps a valid cache
of the frames it finished. Background mode loops directly.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import bpy
import numpy as np

from .avatar_object import (
    COLOR_ATTR,
    MODE_PROP,
    NORMAL_ATTR,
    POINTS_MODIFIER,
    RUN_PROP,
    UID_PROP,
    add_points_modifier,
    avatar_colours,
    corner_vertices,
    is_avatar_object,
    live_avatar,
    points_radius,
)


@dataclasses.dataclass
class BakeSettings:
    """What to bake: frames ``frame_start..frame_end`` (inclusive) into ``directory``."""

    frame_start: int
    frame_end: int
    directory: str
    name: str = "FITE Baked"
    ply: bool = False
    alembic: bool = False
    usd: bool = False


@dataclasses.dataclass
class BakeResult:
    """What a bake wrote: the baked object's name, the cache, frames and points, the PLY
    folder and Alembic file ("" when not asked for); ``cancelled`` when Esc stopped it early
    (the files then hold the frames finished)."""

    baked_object: str
    pc2: str
    frames: int
    points: int
    ply_dir: str = ""
    alembic: str = ""
    cancelled: bool = False
    usd: str = ""


def absolute_folder(directory: str, what: str = "bake folder") -> Path:
    """``directory`` as an absolute path. A ``//`` path is relative to the saved .blend file,
    so on a file that was never saved it is refused instead of landing in whatever folder
    Blender was started from."""
    if directory.startswith("//") and not bpy.data.filepath:
        raise ValueError(f"the {what} {directory!r} is relative to the .blend file: save the "
                         "file first, or choose an absolute folder")
    return Path(bpy.path.abspath(directory)).resolve()


def unique_bake_name(name: str, directory: Path) -> str:
    """``name``, or ``name.001``, ``name.002``, ...: the first that no object has and whose
    cache file does not exist in ``directory``."""
    candidate, k = name, 0
    while (bpy.data.objects.get(candidate) is not None
           or (directory / f"{bpy.path.clean_name(candidate)}.pc2").exists()):
        k += 1
        candidate = f"{name}.{k:03d}"
    return candidate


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
        self.frame_before = self.scene.frame_current
        self.directory = absolute_folder(settings.directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.name = unique_bake_name(settings.name, self.directory)
        stem = bpy.path.clean_name(self.name)
        self.pc2_path = self.directory / f"{stem}.pc2"
        self.ply_dir = self.directory / f"{stem}_ply"
        self.abc_path = self.directory / f"{stem}.abc"
        self.usd_path = self.directory / f"{stem}.usdc"
        self._writer: Any = None
        self._colours = avatar_colours(obj)  # per point, the same in every frame
        # a mesh avatar's PLY frames keep its triangles (the same in every frame)
        self._faces = corner_vertices(obj.data).reshape(-1, 3).astype(np.int64) \
            if str(obj.get(MODE_PROP)) == "MESH" else None
        self._first: tuple[np.ndarray, np.ndarray | None] | None = None
        # a bake visits each frame once: keep the live cache from filling with them
        self._live = live_avatar(obj)
        self._cache_cap = None if self._live is None else self._live.max_cache_bytes
        if self._live is not None:
            self._live.max_cache_bytes = 0

    def _restore_cache(self) -> None:
        if self._live is not None and self._cache_cap is not None:
            self._live.max_cache_bytes = self._cache_cap

    @property
    def total(self) -> int:
        return len(self.frames)

    def step(self) -> bool:
        """Bake the next frame; True once every frame is done."""
        if self.done >= self.total:
            return True
        from fite_core.geometry.pointcache import PC2Writer

        frame = self.frames[self.done]
        self.scene.frame_set(frame)
        pts, nrm = _read_geometry(self.obj)
        if self._writer is None:
            self._writer = PC2Writer(self.pc2_path, len(pts), start=float(frame))
            self._first = (pts.copy(), None if nrm is None else nrm.copy())
        self._writer.append(pts)
        if self.settings.ply:
            from fite_core.geometry.ply import write_ply

            ply_pts, ply_nrm = pts, nrm
            if str(self.obj.get(MODE_PROP)) == "SPLATS":  # the points, not their discs
                from fite_core.geometry.splats import splat_centres

                ply_pts, ply_nrm = splat_centres(pts)
            if self._faces is not None:
                from fite_core.geometry.mesh import vertex_normals

                ply_nrm = vertex_normals(pts, self._faces)
            write_ply(self.ply_dir / f"{frame:06d}.ply", ply_pts, faces=self._faces,
                      normals=ply_nrm, colors=self._colours)
        self.done += 1
        return self.done >= self.total

    def cancel(self) -> BakeResult | None:
        """Stop here: the frames finished so far become the cache and the baked copy (None,
        and no file, when no frame was finished)."""
        if self.done == 0:
            if self._writer is not None:
                self._writer.abort()
            self._restore_cache()
            self.scene.frame_set(self.frame_before)
            return None
        return self._finalize(cancelled=True)

    def finish(self) -> BakeResult:
        """Close the PC2, make the baked copy with its Mesh Cache modifier, export Alembic."""
        while not self.step():
            pass
        return self._finalize(cancelled=False)

    def run(self) -> BakeResult:
        return self.finish()

    def _finalize(self, cancelled: bool) -> BakeResult:
        assert self._writer is not None and self._first is not None
        self._writer.close()
        end = self.frames[self.done - 1]
        baked = self._baked_copy()
        abc = ""
        if self.settings.alembic:
            export_alembic(baked, str(self.abc_path), self.settings.frame_start, end)
            abc = str(self.abc_path)
        usd = ""
        if self.settings.usd:
            export_usd(baked, str(self.usd_path), self.settings.frame_start, end)
            usd = str(self.usd_path)
        self._restore_cache()  # after the exports, which step through the frames too
        self.scene.frame_set(self.frame_before)
        return BakeResult(baked.name, str(self.pc2_path), self.done, len(self._first[0]),
                          str(self.ply_dir) if self.settings.ply else "", abc, cancelled, usd)

    def _baked_copy(self) -> Any:
        assert self._first is not None
        src = self.obj
        mesh = src.data.copy()
        mesh.name = self.name
        first_pts, first_nrm = self._first
        mesh.vertices.foreach_set("co", first_pts.reshape(-1))
        if first_nrm is not None and mesh.attributes.get(NORMAL_ATTR) is not None:
            mesh.attributes[NORMAL_ATTR].data.foreach_set("vector", first_nrm.reshape(-1))
        mesh.update()
        obj = bpy.data.objects.new(self.name, mesh)
        self.collection.objects.link(obj)
        obj.parent = src.parent
        obj.matrix_parent_inverse = src.matrix_parent_inverse.copy()
        obj.matrix_basis = src.matrix_basis.copy()
        for slot in src.material_slots:  # the live object's look
            if slot.material is not None:
                obj.data.materials.append(slot.material)
        obj["fite_baked"] = True
        obj["fite_baked_from"] = str(src.get(RUN_PROP, ""))
        mod = obj.modifiers.new("FITE Cache", "MESH_CACHE")
        mod.cache_format = "PC2"
        mod.filepath = bpy.path.relpath(str(self.pc2_path)) if bpy.data.filepath \
            else str(self.pc2_path)
        mod.time_mode = "FRAME"
        mod.play_mode = "SCENE"
        mod.frame_start = float(self.settings.frame_start)
        mod.frame_scale = 1.0
        mod.interpolation = "NONE"
        mod.deform_mode = "OVERWRITE"
        mod.forward_axis = "POS_Y"
        mod.up_axis = "POS_Z"
        if str(src.get(MODE_PROP, "POINTS")) == "POINTS":
            add_points_modifier(obj, points_radius(src),
                                coloured=src.data.color_attributes.get(COLOR_ATTR) is not None)
        assert UID_PROP not in obj  # no live handler touches the baked copy
        return obj


@contextlib.contextmanager
def _alone_as_vertices(obj: Any) -> Iterator[None]:
    """``obj`` the only selected and the active object, its points modifier off (a points
    avatar then exports its cached vertices, not a point cloud the exporters skip); the
    selection and the modifier come back afterwards."""
    view_layer = bpy.context.view_layer
    selected = [o for o in view_layer.objects if o.select_get()]
    active = view_layer.objects.active
    points = [m for m in obj.modifiers if m.name == POINTS_MODIFIER]
    shown = [(m.show_viewport, m.show_render) for m in points]
    for o in selected:
        o.select_set(False)
    obj.select_set(True)
    view_layer.objects.active = obj
    for m in points:
        m.show_viewport = m.show_render = False
    try:
        yield
    finally:
        for m, (viewport, render) in zip(points, shown, strict=True):
            m.show_viewport, m.show_render = viewport, render
        obj.select_set(False)
        for o in selected:
            o.select_set(True)
        view_layer.objects.active = active


def export_alembic(obj: Any, path: str, frame_start: int, frame_end: int) -> None:
    """Export ``obj`` alone to an Alembic file: its cached vertices, frame by frame.

    Blender's Alembic exporter writes no vertex of a point cloud (it warned "Bounding box is
    null!"), so the points modifier is off for the export (:func:`_alone_as_vertices`)."""
    with _alone_as_vertices(obj):
        bpy.ops.wm.alembic_export(filepath=path, start=frame_start, end=frame_end,
                                  selected=True, export_hair=False, export_particles=False,
                                  vcolors=True)


def export_usd(obj: Any, path: str, frame_start: int, frame_end: int) -> None:
    """Export ``obj`` alone to a USD file (``.usdc``): its cached vertices as time samples
    over ``frame_start..frame_end``, through Blender's own exporter."""
    scene = bpy.context.scene
    span = scene.frame_start, scene.frame_end
    scene.frame_start, scene.frame_end = frame_start, frame_end
    try:
        with _alone_as_vertices(obj):
            bpy.ops.wm.usd_export(filepath=path, selected_objects_only=True,
                                  export_animation=True, export_materials=False,
                                  export_mesh_colors=True)
    finally:
        scene.frame_start, scene.frame_end = span
