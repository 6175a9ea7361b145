"""Headless entry: build a scene (motion + avatar), bake it, save it, optionally render.

    python -m fite_blender.headless.batch --avatar RUN --motion FILE --out scene.blend \
        [--format pc2,abc,usd,ply] [--live] [--render DIR --frames a:b] [--mode points|splats|mesh]
        [--points N] [--body open]
    blender -b -P fite_blender/headless/batch.py -- --avatar RUN --motion FILE --out scene.blend
    python -m fite_blender.headless.batch --avatar RUN --motion FILE --bench [--bench-frames N]

By default the avatar is baked over the motion's frames (:class:`fite_blender.addon.bake.
BakeJob`) into ``scene_cache/`` beside the ``.blend``: a PC2 cache on a Mesh Cache modifier
(and, with ``--format``, Alembic and USD files and PLY frames); the live avatar is removed and every
cache path is saved relative to the ``.blend``, so the folder can be moved and the file plays
on a render node without this project, torch or the extension. ``--live`` keeps the live,
handler-driven avatar instead (it needs the extension and fite_core wherever it is opened).

``--bench`` prints JSON lines: the live handler's per-frame cost (armature read, inference,
geometry write) beside fite_core's bare inference for the same poses, in the same run.
Errors: exit status 2 and one line on stderr. The scene is built by the extension
(:mod:`fite_blender.addon`, registered from the checkout for the run).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

PROG = "fite_blender.headless.batch"


def parse_frames(text: str) -> tuple[int, int]:
    a, sep, b = text.partition(":")
    try:
        lo = int(a)
        hi = int(b) if sep else lo
    except ValueError:
        raise argparse.ArgumentTypeError(f"--frames wants a:b, found {text!r}") from None
    if hi < lo:
        raise argparse.ArgumentTypeError(f"--frames: empty range {text!r}")
    return lo, hi


FORMATS: tuple[str, ...] = ("pc2", "abc", "usd", "ply")


def parse_formats(text: str) -> tuple[str, ...]:
    items = tuple(dict.fromkeys(t.strip().lower() for t in text.split(",") if t.strip()))
    bad = [t for t in items if t not in FORMATS]
    if bad:
        raise argparse.ArgumentTypeError(f"--format: unknown {bad}; choose from {FORMATS}")
    return tuple(dict.fromkeys(("pc2", *items)))


def bake_avatar(context: Any, obj: Any, directory: Path, name: str,
                formats: tuple[str, ...] = ("pc2",)) -> Any:
    """Bake the live avatar ``obj`` over the scene's frames into ``directory`` and remove
    every live avatar object (they need fite_core); returns the
    :class:`~fite_blender.addon.bake.BakeResult`."""
    import bpy

    from fite_blender.addon.avatar_object import avatar_objects
    from fite_blender.addon.bake import BakeJob, BakeSettings
    from fite_core.progress import progress

    scene = context.scene
    job = BakeJob(context, obj, BakeSettings(scene.frame_start, scene.frame_end,
                                             str(directory), name=name, ply="ply" in formats,
                                             alembic="abc" in formats, usd="usd" in formats))
    for _ in progress(range(job.total), "bake"):
        job.step()
    result = job.finish()
    for o in avatar_objects(scene):
        bpy.data.objects.remove(o, do_unlink=True)
    return result


def save_blend(path: Path) -> None:
    """Save the scene to ``path`` with every Mesh Cache path relative to it (the folder can
    move), and no ``.blend1`` backup beside it."""
    import bpy

    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.context.preferences.filepaths.save_version = 0
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    for obj in bpy.data.objects:
        for mod in obj.modifiers:
            if mod.type == "MESH_CACHE" and not mod.filepath.startswith("//"):
                mod.filepath = bpy.path.relpath(mod.filepath)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, allow_abbrev=False,
                                description="Build (and render) a FITE avatar scene headless.")
    p.add_argument("--avatar", required=True, help="stage-two run folder")
    p.add_argument("--motion", required=True,
                   help="AMASS .npz, a FITE/POP frame folder, or a built-in motion name")
    p.add_argument("--out", help="the .blend to write")
    p.add_argument("--body", default="open", help="'open' or an SMPL .pkl/.npz")
    p.add_argument("--mode", choices=("points", "splats", "mesh"), default="points",
                   help="points: spheres; splats: discs along the normals, baked as a mesh; "
                        "mesh: the template-topology mesh")
    p.add_argument("--points", type=int, default=0,
                   help="points (0 = the model's; more are sampled on the template)")
    p.add_argument("--precision", choices=("fp32", "bf16", "auto"), default="auto",
                   help="the networks' arithmetic: auto = bf16 where the CPU or GPU has it")
    p.add_argument("--format", type=parse_formats, default=("pc2",),
                   help="caches of the bake, comma-separated: pc2 (always), abc, usd, ply")
    p.add_argument("--live", action="store_true",
                   help="keep the live, handler-driven avatar instead of baking it")
    p.add_argument("--render", help="folder for rendered PNG frames (Cycles, CPU)")
    p.add_argument("--frames", type=parse_frames, help="frames to render, a:b (inclusive)")
    p.add_argument("--resolution", type=int, default=256, help="render height in pixels")
    p.add_argument("--samples", type=int, default=16, help="Cycles samples")
    p.add_argument("--bench", action="store_true", help="print handler-vs-inference timings")
    p.add_argument("--bench-frames", type=int, default=5)
    return p


def blender_argv(argv: list[str] | None = None) -> list[str]:
    """Arguments after ``--`` when run inside Blender (``blender -b -P batch.py -- ...``)."""
    argv = list(sys.argv if argv is None else argv)
    if "--" in argv:
        return argv[argv.index("--") + 1:]
    return argv[1:] if argv is sys.argv or argv[:1] == sys.argv[:1] else argv


def setup_render(scene: Any, height: int, samples: int) -> None:
    """Cycles on CPU, a camera looking at the figure (which faces -Y), a sun, a floor."""
    import bpy

    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.render.resolution_y = height
    scene.render.resolution_x = max(16, int(height * 0.75))
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    cam_data = bpy.data.cameras.new("FITE Camera")
    cam = bpy.data.objects.new("FITE Camera", cam_data)
    scene.collection.objects.link(cam)
    cam.location = (0.0, -4.5, 1.0)
    cam.rotation_euler = (math.radians(90), 0.0, 0.0)
    cam_data.lens = 40
    scene.camera = cam
    sun = bpy.data.objects.new("FITE Sun", bpy.data.lights.new("FITE Sun", "SUN"))
    sun.data.energy = 3.0
    sun.rotation_euler = (math.radians(40), 0.0, math.radians(20))
    scene.collection.objects.link(sun)
    if scene.world is None:
        scene.world = bpy.data.worlds.new("FITE World")
    scene.world.color = (0.3, 0.3, 0.32)


def frame_camera(scene: Any, obj: Any, frames: tuple[int, int], fill: float = 0.85,
                 samples: int = 5) -> None:
    """Aim the scene camera (looking along +Y, the way the figure faces) so that ``obj`` at
    every frame of ``frames`` fits the image, its height filling ``fill`` of it."""
    import bpy
    import numpy as np

    cam = scene.camera
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    frame_now = scene.frame_current
    for f in sorted({int(round(x)) for x in np.linspace(frames[0], frames[1], samples)}):
        scene.frame_set(f)
        depsgraph = bpy.context.evaluated_depsgraph_get()
        ev = obj.evaluated_get(depsgraph)
        mesh = ev.to_mesh()
        if len(mesh.vertices) == 0:  # points made by geometry nodes: the vertices they show
            ev.to_mesh_clear()
            ev, mesh = None, obj.data
        co = np.empty(len(mesh.vertices) * 3, np.float32)
        mesh.vertices.foreach_get("co", co)
        if ev is not None:
            ev.to_mesh_clear()
        m = np.asarray(obj.matrix_world, dtype=np.float64)
        world = co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
        lo, hi = np.minimum(lo, world.min(0)), np.maximum(hi, world.max(0))
    scene.frame_set(frame_now)
    if not np.all(np.isfinite(lo)):
        return
    centre, size = (lo + hi) / 2.0, hi - lo
    aspect = scene.render.resolution_x / scene.render.resolution_y
    # the sensor (36 mm) spans the image's longer side; the portrait image is taller
    half_fov_v = math.atan(cam.data.sensor_width / 2.0 / cam.data.lens)
    half_fov_h = math.atan(math.tan(half_fov_v) * aspect)
    dist = max(size[2] / 2.0 / fill / math.tan(half_fov_v),
               size[0] / 2.0 / fill / math.tan(half_fov_h))
    cam.data.sensor_fit = "VERTICAL"
    cam.data.sensor_height = cam.data.sensor_width
    cam.location = (float(centre[0]), float(lo[1] - dist), float(centre[2]))
    cam.rotation_euler = (math.radians(90), 0.0, 0.0)
    cam.data.clip_end = max(100.0, 4.0 * dist)
    bpy.context.view_layer.update()


def render_frames(scene: Any, out_dir: Path, frames: tuple[int, int]) -> list[str]:
    import bpy

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for f in range(frames[0], frames[1] + 1):
        scene.frame_set(f)
        path = out_dir / f"frame_{f:05d}.png"
        scene.render.filepath = str(path)
        bpy.ops.render.render(write_still=True)
        written.append(str(path))
    return written


def bench(context: Any, obj: Any, frames: int) -> list[dict]:
    """Per-frame live handler cost vs bare inference on the same poses, same process."""
    from fite_blender.addon import avatar_object

    scene = context.scene
    live = avatar_object.live_avatar(obj)
    arm = avatar_object.armature_of(obj)
    n = max(1, min(frames, scene.frame_end - scene.frame_start + 1))
    rows = []
    bare, handler = [], []
    for i in range(n):
        f = scene.frame_start + i
        scene.frame_set(f)
        pose, transl = avatar_object.current_pose(arm)
        t0 = time.perf_counter()
        live.evaluate(pose, transl)
        bare.append(time.perf_counter() - t0)
        live.clear()
        t0 = time.perf_counter()
        avatar_object.update_avatar_object(obj, f)
        handler.append(time.perf_counter() - t0)
    for i in range(n):  # fill the cache, then time scrubbing over cached frames
        scene.frame_set(scene.frame_start + i)
    t0 = time.perf_counter()
    for i in range(n):
        scene.frame_set(scene.frame_start + i)
    cached = (time.perf_counter() - t0) / n
    b, h = sorted(bare)[n // 2], sorted(handler)[n // 2]
    rows.append({"case": "handler_vs_inference", "points": len(obj.data.vertices),
                 "mode": live.mode, "frames": n, "inference_s": b, "handler_s": h,
                 "overhead": h / b - 1.0, "cached_frame_set_s": cached})
    return rows


def run(args: argparse.Namespace) -> int:
    from fite_core.errors import FiteError

    if not (Path(args.avatar) / "checkpoint.pt").is_file():
        raise FiteError("not a stage-two run folder (no checkpoint.pt)", path=args.avatar)
    import bpy

    from fite_blender import addon
    from fite_blender.addon import operators

    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon.register()
    try:
        context = bpy.context
        arm = operators.import_motion(context, args.motion, args.body)
        obj = operators.load_avatar_onto(context, args.avatar, arm, args.mode.upper(),
                                         args.points, precision=args.precision)
        scene = context.scene
        info: dict[str, Any] = {"armature": arm.name, "avatar": obj.name,
                                "vertices": len(obj.data.vertices),
                                "frames": [scene.frame_start, scene.frame_end]}
        if args.bench:
            for row in bench(context, obj, args.bench_frames):
                print(json.dumps(row), flush=True)
        out = Path(args.out).resolve() if args.out else None
        if out is not None and not args.live:
            baked = bake_avatar(context, obj, out.parent / f"{out.stem}_cache", "FITE Avatar Baked",
                                args.format)
            obj = bpy.data.objects[baked.baked_object]
            info.update(avatar=obj.name, baked={"pc2": baked.pc2, "alembic": baked.alembic,
                                                "usd": baked.usd, "ply_dir": baked.ply_dir,
                                                "frames": baked.frames})
        if args.render:
            setup_render(scene, args.resolution, args.samples)
            frames = args.frames or (scene.frame_start, scene.frame_start)
            frame_camera(scene, obj, frames)
            info["rendered"] = render_frames(scene, Path(args.render), frames)
        if out is not None:
            save_blend(out)
            info["blend"] = str(out)
        if not args.bench:
            print(json.dumps(info), flush=True)
    finally:
        addon.unregister()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(blender_argv(argv) if argv is None else argv)
    if not (args.out or args.render or args.bench):
        print(f"{PROG}: error: give --out, --render or --bench", file=sys.stderr)
        return 2
    try:
        return run(args)
    except Exception as exc:  # one clear line, non-zero status
        try:
            from fite_core.errors import FiteError
        except ImportError:
            FiteError = RuntimeError  # noqa: N806
        kind = "" if isinstance(exc, FiteError | ValueError | OSError) else \
            f"{type(exc).__name__}: "
        print(f"{PROG}: error: {kind}{exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    if __package__ in (None, ""):  # blender -b -P fite_blender/headless/batch.py -- ...
        sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
        from fite_blender.headless.batch import main as _main

        sys.exit(_main(blender_argv()))
    sys.exit(main())
