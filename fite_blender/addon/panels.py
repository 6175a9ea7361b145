"""View3D > Sidebar > "FITE": Motion, Avatar, Bake, Scan, Training, Template panels.

Each panel only draws settings (``scene.fite``), status and operator buttons; when a Python
dependency is missing the panel says which one instead of failing.
"""

from __future__ import annotations

from typing import Any

import bpy

from . import avatar_object, scan, scan_avatar
from .preferences import missing_dependencies


def _missing_box(layout: Any, needed: tuple[str, ...]) -> bool:
    """Draw a warning naming the missing packages; True when something is missing."""
    missing = [m for m in missing_dependencies() if m in needed]
    if not missing:
        return False
    box = layout.box()
    box.label(text="Missing: " + ", ".join(missing), icon="ERROR")
    box.label(text="Edit > Preferences > Add-ons > FITE to install them")
    return True


def _image_preview(layout: Any, name: str, scale: float = 6.0) -> None:
    img = bpy.data.images.get(name)
    if img is None:
        return
    preview = img.preview_ensure()
    layout.label(text=name)
    layout.template_icon(icon_value=preview.icon_id, scale=scale)


class _FitePanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "FITE"


class FITE_PT_motion(_FitePanel, bpy.types.Panel):
    bl_label = "Motion"
    bl_idname = "FITE_PT_motion"

    def draw(self, context):
        layout, s = self.layout, context.scene.fite
        _missing_box(layout, ("numpy", "torch", "fite_core"))
        layout.prop(s, "body")
        layout.operator("fite.import_motion", text="Import SMPL Motion...", icon="IMPORT")
        layout.prop(s, "armature")
        scene = context.scene
        layout.label(text=f"Frames {scene.frame_start}..{scene.frame_end} at "
                          f"{scene.render.fps / scene.render.fps_base:.3g} fps")


class FITE_PT_avatar(_FitePanel, bpy.types.Panel):
    bl_label = "Avatar"
    bl_idname = "FITE_PT_avatar"

    def draw(self, context):
        layout, s = self.layout, context.scene.fite
        _missing_box(layout, ("torch", "scipy", "fite_core"))
        row = layout.row(align=True)
        row.prop(s, "run_dir")
        row.operator("fite.use_shipped_avatar", text="", icon="PACKAGE")
        layout.prop(s, "armature")
        row = layout.row()
        row.prop(s, "mode", expand=True)
        layout.prop(s, "points")
        layout.prop(s, "precision")
        layout.operator("fite.load_avatar", icon="OUTLINER_OB_POINTCLOUD")
        layout.operator("fite.colors_from_scan", icon="COLOR")
        obj = context.active_object
        live = avatar_object.live_avatar(obj) if avatar_object.is_avatar_object(obj) else None
        if live is not None:
            box = layout.box()
            box.label(text=f"{obj.name}: {len(obj.data.vertices)} {live.mode.lower()} "
                           f"vertices")
            box.label(text=f"inference {live.last_eval_s * 1e3:.0f} ms, frame "
                           f"{live.last_handler_s * 1e3:.0f} ms")
            box.label(text=f"cache {len(live.cache)} frames, {live.cache_bytes / 2**20:.1f} MB"
                           f" (hits {live.hits}, misses {live.misses})")


class FITE_PT_bake(_FitePanel, bpy.types.Panel):
    bl_label = "Bake"
    bl_idname = "FITE_PT_bake"

    def draw(self, context):
        layout, s, scene = self.layout, context.scene.fite, context.scene
        layout.label(text=f"Scene frames {scene.frame_start}..{scene.frame_end}")
        layout.prop(s, "bake_dir")
        row = layout.row()
        row.prop(s, "bake_ply")
        row.prop(s, "bake_alembic")
        row.prop(s, "bake_usd")
        op = layout.operator("fite.bake", icon="RENDER_ANIMATION")
        op.ply, op.alembic, op.usd = s.bake_ply, s.bake_alembic, s.bake_usd
        op.directory = s.bake_dir
        last = getattr(context.window_manager, "fite_last_bake", "")
        if last:
            layout.label(text="Last bake: " + last[:80])


class FITE_PT_scan(_FitePanel, bpy.types.Panel):
    bl_label = "Scan"
    bl_idname = "FITE_PT_scan"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout, s = self.layout, context.scene.fite_scan
        status = context.window_manager.fite_scan_status
        running = scan.fit_running()
        _missing_box(layout, scan.FIT_REQUIRES)
        obj, hint = scan.find_scan(context)
        if obj is None:
            box = layout.box()
            box.label(text="Select the scan: a mesh object", icon="INFO")
            box.label(text="imported with File > Import (OBJ, PLY, STL, glTF)")
        else:
            layout.label(text=f"Scan: {obj.name} ({len(obj.data.vertices)} vertices)",
                         icon="OUTLINER_OB_MESH")
        layout.prop(context.scene.fite, "body")
        layout.prop(s, "config_path")
        row = layout.row()
        row.enabled = not running and obj is not None
        row.operator("fite.scan_fit", icon="ARMATURE_DATA")
        row = layout.row()
        row.enabled = running
        row.operator("fite.scan_cancel", icon="CANCEL")
        if status.message:
            layout.label(text=status.message)
        rig = scan.fitted_rig(context)
        if rig is None:
            return
        arm, mesh = rig
        box = layout.box()
        box.label(text=f"{mesh.name} on {arm.name} ({s.body_spec.rsplit('/', 1)[-1]})",
                  icon="OUTLINER_OB_ARMATURE")
        col = box.column(align=True)
        col.label(text="Shape")
        for item in s.shape:
            wide = item.lo < 0.0 or item.hi > 1.0
            col.prop(item, "value_wide" if wide else "value", text=item.name, slider=True)
        box.label(text="Pose: edit the armature's bones in Pose Mode")
        row = box.row()
        row.enabled = not running
        row.operator("fite.scan_refit", icon="FILE_REFRESH")
        box.prop(s, "subject_out")
        box.operator("fite.scan_write_subject", icon="EXPORT")
        box = layout.box()
        box.label(text="Avatar from this scan", icon="OUTLINER_OB_POINTCLOUD")
        _missing_box(box, scan_avatar.AVATAR_REQUIRES)
        box.prop(s, "avatar_out")
        row = box.row()
        row.prop(s, "avatar_profile")
        row.prop(s, "avatar_points")
        box.prop(s, "prior_dir")
        making = scan_avatar.avatar_running()
        row = box.row()
        row.enabled = not making and not running
        row.operator("fite.scan_avatar", icon="PLAY")
        row = box.row()
        row.enabled = making
        row.operator("fite.scan_avatar_cancel", icon="CANCEL")
        avatar_status = context.window_manager.fite_scan_avatar_status
        if avatar_status.message:
            box.label(text=avatar_status.message[:90])


class FITE_PT_training(_FitePanel, bpy.types.Panel):
    bl_label = "Training"
    bl_idname = "FITE_PT_training"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout, s = self.layout, context.scene.fite
        status = context.window_manager.fite_train
        _missing_box(layout, ("torch", "scipy", "trimesh", "skimage", "igl", "fite_core"))
        layout.row().prop(s, "train_kind", expand=True)
        layout.prop(s, "subject_dir")
        if s.train_kind == "AVATAR":
            layout.prop(s, "template_path")
        layout.prop(s, "profile")
        layout.prop(s, "train_out")
        row = layout.row()
        row.enabled = not status.running
        row.operator("fite.train_start", icon="PLAY")
        row = layout.row()
        row.enabled = status.running
        row.operator("fite.train_cancel", icon="CANCEL")
        if status.message:
            layout.label(text=status.message)
        if status.total:
            layout.label(text=f"step {status.step}/{status.total}  loss {status.loss:.4g}  "
                              f"{status.elapsed:.0f} s")
        _image_preview(layout, "FITE Loss")


class FITE_PT_template(_FitePanel, bpy.types.Panel):
    bl_label = "Template Inspection"
    bl_idname = "FITE_PT_template"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout, s = self.layout, context.scene.fite
        layout.prop(s, "template_path")
        layout.operator("fite.template_show", icon="MESH_DATA")
        layout.prop(s, "joint")
        layout.operator("fite.template_weights", icon="GROUP_VERTEX")
        box = layout.box()
        box.prop(s, "field_path")
        row = box.row()
        row.prop(s, "slice_axis", expand=True)
        box.prop(s, "slice_offset")
        box.operator("fite.field_slice", icon="TEXTURE")
        _image_preview(box, "FITE Field Slice")
        layout.operator("fite.posmaps", icon="IMAGE_DATA")
        grid = layout.grid_flow(columns=2)
        for k in range(4):
            _image_preview(grid, f"FITE Posmap {k}", 4.0)
        layout.operator("fite.features_pca", icon="COLOR")


CLASSES = (FITE_PT_motion, FITE_PT_avatar, FITE_PT_bake, FITE_PT_scan, FITE_PT_training,
           FITE_PT_template)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)


def unregister() -> None:
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
