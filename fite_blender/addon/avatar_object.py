"""The live "FITE Avatar" object: geometry that follows an armature's pose every frame.

An avatar object is a mesh whose vertices are the avatar's output for the armature's pose
at the current frame, rewritten by a ``frame_change_post`` handler:

* ``POINTS``: one vertex per point, a ``fite_normal`` point attribute (FLOAT_VECTOR) and a
  Geometry Nodes "Mesh to Points" modifier, so the points render (Cycles and EEVEE) as
  small spheres coloured by their normals;
* ``SPLATS``: one disc (a hexagon, :mod:`fite_core.geometry.splats`) per point, normal to
  the predicted normal and sized from the point spacing: a closed surface in Cycles and
  EEVEE that bakes, exports and plays as plain mesh geometry (the orientation is in the
  vertices, so a position cache carries it);
* ``MESH``: the template-topology mesh (``avatar.pose_mesh`` / ``avatar.mesh_faces``).

Coordinates stay in body space (Y-up): the object is parented to the armature with an
identity local transform, so it inherits exactly the armature's Y-up -> Z-up rotation.
Results are cached per frame by :class:`fite_core.avatar.live.LiveAvatar` (with the pose
they were computed for, so an edited pose is recomputed): scrubbing back is a copy, not an
inference.

The live avatars live in the extension's :class:`.preferences.Runtime` (``live``),
keyed by the object's ``fite_uid`` custom property; after a file load the avatar is reloaded
from the object's ``fite_run_dir`` the first time the handler meets it.
"""

from __future__ import annotations

import time
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any

import bpy
import numpy as np
from bpy.app.handlers import persistent

from .preferences import runtime

if TYPE_CHECKING:
    from fite_core.avatar.live import AvatarLike, LiveAvatar

UID_PROP = "fite_uid"
RUN_PROP = "fite_run_dir"
MODE_PROP = "fite_mode"
ARMATURE_PROP = "fite_armature"
POINTS_PROP = "fite_points"
PRECISION_PROP = "fite_precision"
SPLAT_RADIUS_PROP = "fite_splat_radius"
NORMAL_ATTR = "fite_normal"
COLOR_ATTR = "fite_color"
NODE_GROUP = "FITE Mesh to Points"
COLOR_NODE_GROUP = "FITE Mesh to Points (colour)"
MATERIAL = "FITE Points"
COLOR_MATERIAL = "FITE Colour"
COLORS_FILE = "colors.npz"
"""Beside a run's checkpoint: the per-point colours given to its avatar objects, by point
set (``points_N`` / ``mesh_N``), so the next object of that run gets them too."""
SURFACE_MATERIAL = "FITE Surface"
POINTS_MODIFIER = "FITE Points"
DEFAULT_RADIUS = 0.004
SPLAT_COVERAGE = 0.6
"""Sphere radius over the median spacing of the points: neighbouring spheres overlap, so a
dense avatar reads as a closed surface instead of a sprinkle of dots."""
DISC_COVERAGE = 0.9
"""Disc radius over the median spacing: flat discs need more overlap than spheres to leave
no gap where the surface curves."""


# ------------------------------------------------------------------ loading


def load_avatar(run_dir: str | Path, precision: str = "fp32") -> Any:
    """``fite_core.avatar.Avatar.load(run_dir, precision=...)`` (imported here: torch is
    optional)."""
    from fite_core.avatar.model import Avatar

    return Avatar.load(run_dir, precision=precision)


def is_avatar_object(obj: Any) -> bool:
    return obj is not None and obj.type == "MESH" and UID_PROP in obj


def live_avatar(obj: Any) -> LiveAvatar | None:
    """The :class:`LiveAvatar` of an avatar object, reloading it from its run folder after a
    file load (None when that is impossible, e.g. a dependency is missing)."""
    if not is_avatar_object(obj):
        return None
    rt = runtime()
    uid = str(obj[UID_PROP])
    live = rt.live.get(uid)
    run_dir = str(obj.get(RUN_PROP, ""))
    if live is not None and (not run_dir or live.run_dir == run_dir):
        return live
    if not run_dir or rt.live.get(uid + ":failed") == run_dir:
        return None
    try:
        avatar = load_avatar(run_dir, str(obj.get(PRECISION_PROP, "fp32")))
    except Exception as exc:  # a missing dependency or a moved run folder
        print(f"FITE: cannot reload avatar for {obj.name!r} from {run_dir}: {exc}")
        rt.live[uid + ":failed"] = run_dir
        return None
    from fite_core.avatar.live import LiveAvatar

    n = int(obj.get(POINTS_PROP, 0)) or None
    live = LiveAvatar(avatar, run_dir, str(obj.get(MODE_PROP, "POINTS")), n)
    rt.live[uid] = live
    return live


def armature_of(obj: Any) -> Any | None:
    name = obj.get(ARMATURE_PROP, "")
    arm = bpy.data.objects.get(name) if name else None
    return arm if arm is not None and arm.type == "ARMATURE" else None


# ------------------------------------------------------------------ geometry


def points_node_group(radius: float = DEFAULT_RADIUS, coloured: bool = False) -> Any:
    """The Geometry Nodes group "FITE Mesh to Points" (Geometry, Radius -> Geometry), whose
    points take :func:`points_material` (or, ``coloured``, :func:`colour_material`)."""
    name = COLOR_NODE_GROUP if coloured else NODE_GROUP
    ng = bpy.data.node_groups.get(name)
    if ng is not None:
        return ng
    ng = bpy.data.node_groups.new(name, "GeometryNodeTree")
    ng.interface.new_socket(name="Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    sock = ng.interface.new_socket(name="Radius", in_out="INPUT", socket_type="NodeSocketFloat")
    sock.default_value = radius
    sock.min_value = 0.0
    ng.interface.new_socket(name="Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = ng.nodes, ng.links
    gin = nodes.new("NodeGroupInput")
    gout = nodes.new("NodeGroupOutput")
    m2p = nodes.new("GeometryNodeMeshToPoints")
    m2p.mode = "VERTICES"
    setmat = nodes.new("GeometryNodeSetMaterial")
    setmat.inputs["Material"].default_value = colour_material() if coloured else \
        points_material()
    gin.location, m2p.location, setmat.location, gout.location = (-400, 0), (-150, 0), \
        (100, 0), (350, 0)
    links.new(gin.outputs[0], m2p.inputs["Mesh"])
    links.new(gin.outputs[1], m2p.inputs["Radius"])
    links.new(m2p.outputs["Points"], setmat.inputs["Geometry"])
    links.new(setmat.outputs["Geometry"], gout.inputs[0])
    return ng


def _new_principled_material(name: str) -> tuple[Any, Any]:
    """``(material, its Principled BSDF node)`` of a new node material ``name``."""
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:  # Blender < 5: node trees are opt-in
        mat.use_nodes = True
    return mat, next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")


def points_material() -> Any:
    """A material colouring points by their ``fite_normal`` attribute (n * 0.5 + 0.5)."""
    mat = bpy.data.materials.get(MATERIAL)
    if mat is not None:
        return mat
    mat, bsdf = _new_principled_material(MATERIAL)
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    attr = nodes.new("ShaderNodeAttribute")
    attr.attribute_name = NORMAL_ATTR
    attr.location = (-600, 200)
    mad = nodes.new("ShaderNodeVectorMath")
    mad.operation = "MULTIPLY_ADD"
    mad.inputs[1].default_value = (0.5, 0.5, 0.5)
    mad.inputs[2].default_value = (0.5, 0.5, 0.5)
    mad.location = (-350, 200)
    links.new(attr.outputs["Vector"], mad.inputs[0])
    links.new(mad.outputs["Vector"], bsdf.inputs["Base Color"])
    return mat


def splat_mesh_vertices(obj: Any, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """The disc vertices ``[N * sides, 3]`` of a ``SPLATS`` object for ``points [N, 3]``."""
    from fite_core.geometry.splats import splat_vertices

    return splat_vertices(points, normals, float(obj.get(SPLAT_RADIUS_PROP, DEFAULT_RADIUS)))


def colour_material() -> Any:
    """A material whose base colour is the ``fite_color`` attribute (colours from a scan)."""
    mat = bpy.data.materials.get(COLOR_MATERIAL)
    if mat is not None:
        return mat
    mat, bsdf = _new_principled_material(COLOR_MATERIAL)
    attr = mat.node_tree.nodes.new("ShaderNodeAttribute")
    attr.attribute_name = COLOR_ATTR
    attr.location = (-400, 200)
    mat.node_tree.links.new(attr.outputs["Color"], bsdf.inputs["Base Color"])
    bsdf.inputs["Roughness"].default_value = 0.7
    return mat


def avatar_points(obj: Any) -> np.ndarray:
    """The object-space points ``[N, 3]`` an avatar object shows now: its vertices, or its
    discs' centres for ``SPLATS``."""
    mesh = obj.data
    co = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    if obj.get(MODE_PROP) == "SPLATS":
        from fite_core.geometry.splats import splat_centres

        co = splat_centres(co)[0]
    return co


def corner_vertices(mesh: Any) -> np.ndarray:
    """``[L]`` int32: the vertex of each face corner (loop) of ``mesh``."""
    loops = np.empty(len(mesh.loops), np.int32)
    mesh.loops.foreach_get("vertex_index", loops)
    return loops


def set_avatar_colours(obj: Any, colours: np.ndarray) -> None:
    """Give an avatar object per-point RGBA ``colours [N, 4]`` (linear, 0..1) as its
    ``fite_color`` attribute, shown by :func:`colour_material`; the colours stay with the
    points in every frame and in bakes.

    Points keep them as a float point attribute (PLY frames carry it). Splats and meshes
    keep them as 8-bit face-corner colours, the one kind Blender's Alembic exporter writes.
    """
    from fite_core.geometry.splats import SPLAT_SIDES

    mesh = obj.data
    colours = np.asarray(colours, np.float32).reshape(-1, 4)
    if obj.get(MODE_PROP) == "SPLATS":
        colours = np.repeat(colours, SPLAT_SIDES, axis=0)
    if len(colours) != len(mesh.vertices):
        raise ValueError(f"{obj.name}: {len(colours)} colours for {len(mesh.vertices)} "
                         "vertices")
    old = mesh.color_attributes.get(COLOR_ATTR)
    if old is not None:
        mesh.color_attributes.remove(old)
    if len(mesh.polygons):
        attr = mesh.color_attributes.new(COLOR_ATTR, "BYTE_COLOR", "CORNER")
        colours = colours[corner_vertices(mesh)]
    else:
        attr = mesh.color_attributes.new(COLOR_ATTR, "FLOAT_COLOR", "POINT")
    attr.data.foreach_set("color", np.ascontiguousarray(colours).reshape(-1))
    mesh.color_attributes.active_color = attr
    mesh.color_attributes.render_color_index = mesh.color_attributes.find(COLOR_ATTR)
    mod = obj.modifiers.get(POINTS_MODIFIER)
    if mod is not None:  # points: the coloured twin of the group, same radius socket
        radius = points_radius(obj)
        mod.node_group = points_node_group(coloured=True)
        mod[mod.node_group.interface.items_tree["Radius"].identifier] = radius
    else:
        mesh.materials.clear()
        mesh.materials.append(colour_material())
    mesh.update()


def _colours_key(mode: str, count: int) -> str:
    return f"{'mesh' if mode == 'MESH' else 'points'}_{count}"


def save_run_colours(obj: Any, colours: np.ndarray) -> Path | None:
    """Keep ``colours [N, 4]`` of an avatar object in its run folder (:data:`COLORS_FILE`),
    beside those of its other point sets; None when the object has no run folder."""
    from fite_core.fileio import load_npz, save_npz_atomic

    run = str(obj.get(RUN_PROP, ""))
    if not run:
        return None
    path = Path(run) / COLORS_FILE
    kept = dict(load_npz(path)) if path.exists() else {}
    kept[_colours_key(str(obj.get(MODE_PROP, "POINTS")), len(colours))] = \
        np.asarray(colours, np.float32)
    save_npz_atomic(path, **kept)
    return path


def run_colours(run_dir: str | Path, mode: str, count: int) -> np.ndarray | None:
    """The colours kept for ``count`` points (or mesh vertices) of ``mode`` in a run
    folder, None when there are none."""
    from fite_core.fileio import load_npz

    path = Path(run_dir) / COLORS_FILE
    if not run_dir or not path.exists():
        return None
    return load_npz(path).get(_colours_key(mode, count))


def avatar_colours(obj: Any) -> np.ndarray | None:
    """The per-point RGBA ``[N, 4]`` of an avatar object (or its baked copy), None without."""
    from fite_core.geometry.splats import SPLAT_SIDES

    mesh = obj.data
    attr = mesh.color_attributes.get(COLOR_ATTR)
    if attr is None:
        return None
    values = np.empty(len(attr.data) * 4, np.float32)
    attr.data.foreach_get("color", values)
    values = values.reshape(-1, 4)
    if attr.domain == "CORNER":
        out = np.zeros((len(mesh.vertices), 4), np.float32)
        out[corner_vertices(mesh)] = values
        values = out
    return values[::SPLAT_SIDES] if obj.get(MODE_PROP) == "SPLATS" else values


def write_geometry(obj: Any, points: np.ndarray, normals: np.ndarray | None) -> None:
    """Write ``points [N,3]`` (and ``normals [N,3]``) into the object's mesh in place (as
    discs for a ``SPLATS`` object)."""
    mesh = obj.data
    if obj.get(MODE_PROP) == "SPLATS" and normals is not None:
        points, normals = splat_mesh_vertices(obj, points, normals), None
    n = len(mesh.vertices)
    if points.shape != (n, 3):
        raise ValueError(f"{obj.name}: avatar gave {points.shape[0]} points, mesh has {n}")
    mesh.vertices.foreach_set("co", points.reshape(-1))
    if normals is not None:
        attr = mesh.attributes.get(NORMAL_ATTR)
        if attr is None:
            attr = mesh.attributes.new(NORMAL_ATTR, "FLOAT_VECTOR", "POINT")
        attr.data.foreach_set("vector", normals.reshape(-1))
    mesh.update()


def new_points_mesh(name: str, points: np.ndarray, normals: np.ndarray | None) -> Any:
    """A mesh of vertices only, ``points [N,3]``, with ``normals [N,3]`` (when given) as the
    ``fite_normal`` point attribute, filled in bulk."""
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(points))
    mesh.vertices.foreach_set("co", np.ascontiguousarray(points, np.float32).reshape(-1))
    if normals is not None:
        attr = mesh.attributes.new(NORMAL_ATTR, "FLOAT_VECTOR", "POINT")
        attr.data.foreach_set("vector", np.ascontiguousarray(normals, np.float32).reshape(-1))
    mesh.update()
    return mesh


def new_faces_mesh(name: str, vertices: np.ndarray, faces: np.ndarray, smooth: bool = False
                   ) -> Any:
    """A mesh from ``vertices [V,3]`` and polygons of one size ``faces [F,k]`` (triangles,
    quads), filled in bulk; edges computed, validated; shaded smooth (normals interpolated
    from the vertices') when ``smooth``, else flat."""
    faces = np.asarray(faces)
    verts = np.ascontiguousarray(vertices, np.float32).reshape(-1, 3)
    polys = np.ascontiguousarray(faces, np.int32).reshape(len(faces), -1)
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(verts))
    mesh.vertices.foreach_set("co", verts.reshape(-1))
    mesh.loops.add(polys.size)
    mesh.loops.foreach_set("vertex_index", polys.reshape(-1))
    mesh.polygons.add(len(polys))
    mesh.polygons.foreach_set("loop_start",
                              np.arange(0, polys.size, max(polys.shape[1], 1), dtype=np.int32))
    mesh.polygons.foreach_set("use_smooth", np.full(len(polys), bool(smooth)))
    mesh.update(calc_edges=True)
    mesh.validate()
    return mesh


def add_points_modifier(obj: Any, radius: float = DEFAULT_RADIUS, coloured: bool = False
                        ) -> Any:
    """The Geometry Nodes modifier that shows ``obj``'s vertices as spheres of ``radius``
    (coloured by ``fite_color`` when ``coloured``)."""
    mod = obj.modifiers.new(POINTS_MODIFIER, "NODES")
    group = points_node_group(coloured=coloured)
    mod.node_group = group
    mod[group.interface.items_tree["Radius"].identifier] = float(radius)
    return mod


def points_radius(obj: Any) -> float:
    """The sphere radius of ``obj``'s points modifier (:data:`DEFAULT_RADIUS` without one)."""
    mod = obj.modifiers.get(POINTS_MODIFIER)
    if mod is None or mod.node_group is None:
        return DEFAULT_RADIUS
    ident = mod.node_group.interface.items_tree["Radius"].identifier
    return float(mod.get(ident, DEFAULT_RADIUS))


def splat_radius(points: np.ndarray, coverage: float = SPLAT_COVERAGE) -> float:
    """A sphere (or, with :data:`DISC_COVERAGE`, disc) radius for ``points [N, 3]`` that
    closes the surface they sample (``coverage`` x their median spacing;
    :data:`DEFAULT_RADIUS` for one point)."""
    from fite_core.geometry.sampling import point_spacing

    spacing = point_spacing(points)
    return coverage * spacing if spacing > 0 else DEFAULT_RADIUS


def surface_material() -> Any:
    """A plain cloth-like material for the mesh mode (the template-topology surface)."""
    mat = bpy.data.materials.get(SURFACE_MATERIAL)
    if mat is not None:
        return mat
    mat, bsdf = _new_principled_material(SURFACE_MATERIAL)
    bsdf.inputs["Base Color"].default_value = (0.55, 0.6, 0.72, 1.0)
    bsdf.inputs["Roughness"].default_value = 0.65
    mat.diffuse_color = (0.55, 0.6, 0.72, 1.0)
    return mat


def hide_body_meshes(armature: Any) -> None:
    """Keep the minimal body under a clothed avatar out of renders (it would show through the
    clothing and hide the points) and draw it as a wireframe in the viewport."""
    for child in armature.children:
        if child.type == "MESH" and UID_PROP not in child and not child.get("fite_baked"):
            child.hide_render = True
            child.display_type = "WIRE"


def current_pose(armature: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(pose [72], transl [3])`` float32 of the armature now, body frame
    (:func:`.armature.read_pose`)."""
    from .armature import read_pose

    pose, transl = read_pose(armature)
    return np.asarray(pose, np.float32).reshape(72), np.asarray(transl, np.float32).reshape(3)


def create_avatar_object(
    context: Any,
    avatar: AvatarLike,
    armature: Any,
    *,
    run_dir: str = "",
    mode: str = "POINTS",
    points: int | None = None,
    name: str = "FITE Avatar",
    radius: float | None = None,
    precision: str = "fp32",
) -> Any:
    """Create the live avatar object for ``avatar`` driven by ``armature``.

    ``mode`` is ``"POINTS"`` (spheres of ``radius``; default :func:`splat_radius` of the
    points), ``"SPLATS"`` (discs of ``radius``, default :data:`DISC_COVERAGE` x the point
    spacing, with :func:`surface_material`) or ``"MESH"`` (the template-topology mesh with
    :func:`surface_material`);
    ``points`` limits the point count (None = all). The object is linked to the active
    collection, parented to the armature with an identity local transform, and shows the
    armature's current pose; the armature's body mesh leaves the renders
    (:func:`hide_body_meshes`).
    """
    from fite_core.avatar.live import MODES, LiveAvatar

    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, found {mode!r}")
    live = LiveAvatar(avatar, str(run_dir), mode, points)
    pose, transl = current_pose(armature)
    pts, nrm = live.evaluate(pose, transl)
    disc_radius = 0.0
    if mode == "MESH":
        mesh = new_faces_mesh(name, pts, np.asarray(avatar.mesh_faces), smooth=True)
    elif mode == "SPLATS":
        from fite_core.geometry.splats import splat_faces, splat_vertices

        disc_radius = float(radius) if radius is not None else \
            splat_radius(pts, DISC_COVERAGE)
        mesh = new_faces_mesh(name, splat_vertices(pts, nrm, disc_radius),
                              splat_faces(len(pts)))
    else:
        mesh = new_points_mesh(name, pts, nrm)
    obj = bpy.data.objects.new(name, mesh)
    context.collection.objects.link(obj)
    obj.parent = armature
    obj.matrix_parent_inverse.identity()
    obj.matrix_basis.identity()
    uid = uuid.uuid4().hex
    obj[UID_PROP] = uid
    obj[RUN_PROP] = str(run_dir)
    obj[MODE_PROP] = mode
    obj[ARMATURE_PROP] = armature.name
    obj[POINTS_PROP] = int(points or 0)
    obj[PRECISION_PROP] = str(precision)
    if mode == "SPLATS":
        obj[SPLAT_RADIUS_PROP] = disc_radius
    if mode == "POINTS":
        add_points_modifier(obj, splat_radius(pts) if radius is None else radius)
    else:
        mesh.materials.append(surface_material())
    kept = run_colours(run_dir, mode, len(pts))
    if kept is not None:  # coloured from a scan before
        set_avatar_colours(obj, kept)
    hide_body_meshes(armature)
    live.store(context.scene.frame_current, pose, transl, pts, nrm)
    runtime().live[uid] = live
    return obj


def update_avatar_object(obj: Any, frame: int) -> bool:
    """Pose ``obj`` for ``frame`` from its armature (cached). False if it cannot."""
    t0 = time.perf_counter()
    live = live_avatar(obj)
    arm = armature_of(obj)
    if live is None or arm is None:
        return False
    pose, transl = current_pose(arm)
    pts, nrm = live.lookup(int(frame), pose, transl)
    write_geometry(obj, pts, nrm)
    live.last_handler_s = time.perf_counter() - t0
    return True


def avatar_objects(scene: Any) -> list[Any]:
    return [o for o in scene.objects if is_avatar_object(o) and o.get(RUN_PROP) is not None
            and not o.get("fite_baked", False)]


@persistent
def on_frame_change(scene: Any, depsgraph: Any = None) -> None:
    """``frame_change_post``: pose every live avatar object of ``scene``."""
    for obj in avatar_objects(scene):
        try:
            update_avatar_object(obj, scene.frame_current)
        except Exception as exc:  # never break playback; say why once per frame
            print(f"FITE: {obj.name}: {exc}")


@persistent
def on_load_post(*_args: Any) -> None:
    """A new file: forget cached results (the avatars reload on demand)."""
    for key in [k for k in runtime().live if k.endswith(":failed")]:
        del runtime().live[key]
    for live in runtime().live.values():
        live.clear()


HANDLERS = ((bpy.app.handlers.frame_change_post, on_frame_change),
            (bpy.app.handlers.load_post, on_load_post))


def register() -> None:
    for lst, fn in HANDLERS:
        if fn not in lst:
            lst.append(fn)


def unregister() -> None:
    for lst, fn in HANDLERS:
        while fn in lst:
            lst.remove(fn)
    runtime().live.clear()
