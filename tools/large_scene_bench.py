"""Large scenes in headless Blender: a dense avatar live and baked, and a long bake's memory.

    python tools/large_scene_bench.py [--avatar RUN] [--points 50000] [--frames 40]
        [--long-frames 1000] [--long-points 2000] [--work DIR]

One JSON line per case, each beside its reference from the same run:

- ``live``: seconds per frame of the live avatar (the frame handler, cache missed) beside the
  bare inference of the same poses, and a scrub over cached frames;
- ``bake``: seconds per baked frame, the PC2 size, and baked playback (frame changes with only
  the Mesh Cache driven copy in the scene) beside the live handler's seconds per frame;
- ``long_bake``: process memory (RSS) every 10 % of a long bake at a preview point budget,
  against its first sample (the bake streams to disk, so it stays flat);
- ``cancel``: a bake stopped part-way (what Esc does) and its PC2 read back: as many frames
  as were finished.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def rss_mb() -> float:
    """This process's resident memory in MiB (Linux ``/proc``; 0 elsewhere)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def main() -> int:
    sys.path.insert(0, str(ROOT))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    ap.add_argument("--avatar", default=None, help="stage-two run (default: the shipped one)")
    ap.add_argument("--points", type=int, default=50_000)
    ap.add_argument("--frames", type=int, default=40, help="frames of the dense cases")
    ap.add_argument("--long-frames", type=int, default=1000)
    ap.add_argument("--long-points", type=int, default=2000)
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args()

    import bpy

    from fite_blender import addon
    from fite_blender.addon import avatar_object, operators
    from fite_blender.addon.bake import BakeJob, BakeSettings
    from fite_blender.headless.batch import bench
    from fite_core.avatar.model import shipped_avatar_dir
    from fite_core.geometry.pointcache import read_pc2

    run = args.avatar or str(shipped_avatar_dir())
    work = args.work or Path(tempfile.mkdtemp(prefix="fite_large_"))
    work.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon.register()
    try:
        ctx = bpy.context
        scene = ctx.scene
        arm = operators.import_motion(ctx, f"walk:{args.frames}", "open")
        obj = operators.load_avatar_onto(ctx, run, arm, "POINTS", args.points,
                                         precision="auto")
        row = bench(ctx, obj, args.frames)[0]
        print(json.dumps({**row, "case": "live"}), flush=True)

        avatar_object.live_avatar(obj).clear()  # the bake poses every frame afresh
        t0 = time.perf_counter()
        job = BakeJob(ctx, obj, BakeSettings(scene.frame_start, scene.frame_end, str(work),
                                             name="Dense"))
        res = job.finish()
        bake_s = (time.perf_counter() - t0) / res.frames
        bpy.data.objects.remove(obj)  # only the baked copy is left to play
        baked = bpy.data.objects[res.baked_object]
        t0 = time.perf_counter()
        for f in range(scene.frame_start, scene.frame_end + 1):
            scene.frame_set(f)
            baked.evaluated_get(ctx.evaluated_depsgraph_get())
        play_s = (time.perf_counter() - t0) / res.frames
        print(json.dumps({"case": "bake", "points": res.points, "frames": res.frames,
                          "bake_s_per_frame": round(bake_s, 4),
                          "pc2_mb": round(Path(res.pc2).stat().st_size / 2**20, 2),
                          "baked_playback_s_per_frame": round(play_s, 5),
                          "live_handler_s_per_frame": round(row["handler_s"], 4)}),
              flush=True)

        bpy.ops.wm.read_factory_settings(use_empty=True)
        arm = operators.import_motion(ctx, f"walk:{args.long_frames}", "open")
        obj = operators.load_avatar_onto(ctx, run, arm, "POINTS", args.long_points,
                                         precision="auto")
        scene = ctx.scene
        job = BakeJob(ctx, obj, BakeSettings(scene.frame_start, scene.frame_end, str(work),
                                             name="Long"))
        samples, every = [], max(1, job.total // 10)
        t0 = time.perf_counter()
        while not job.step():
            if job.done % every == 0:
                samples.append(round(rss_mb(), 1))
        res = job.finish()
        live = avatar_object.live_avatar(obj)
        print(json.dumps({"case": "long_bake", "points": res.points, "frames": res.frames,
                          "seconds": round(time.perf_counter() - t0, 1),
                          "rss_mb_every_tenth": samples,
                          "rss_growth_mb": round(samples[-1] - samples[0], 1),
                          "live_cache_mb": round(live.cache_bytes / 2**20, 1),
                          "pc2_mb": round(Path(res.pc2).stat().st_size / 2**20, 2)}),
              flush=True)

        stop_at = max(1, min(37, job.total - 1))
        job = BakeJob(ctx, obj, BakeSettings(scene.frame_start, scene.frame_end, str(work),
                                             name="Cancelled"))
        for _ in range(stop_at):
            job.step()
        res = job.cancel()
        frames = read_pc2(res.pc2)
        print(json.dumps({"case": "cancel", "stopped_after": stop_at,
                          "pc2_frames": int(frames.shape[0]), "cancelled": res.cancelled,
                          "valid": bool(frames.shape[0] == stop_at and res.cancelled)}),
              flush=True)
    finally:
        addon.unregister()
    return 0


if __name__ == "__main__":
    sys.exit(main())
