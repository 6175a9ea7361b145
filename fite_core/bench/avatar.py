"""Stage-two inference speed (``fite avatar bench``)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from fite_core.avatar.config import profile_config as avatar_profile
from fite_core.avatar.decode import SubjectState, decode_points
from fite_core.avatar.networks import GEOM_CHANNELS, make_nets
from fite_core.avatar.posmap import PosmapConfig, PosmapRenderer
from fite_core.bench.reference import matmul_gflops
from fite_core.body.files import load_body
from fite_core.device import resolve_device
from fite_core.template.package import ClothedTemplate, template_from_body

# ------------------------------------------------------------------- benchmark














def bench_avatar(profiles: tuple[str, ...] = ("cpu", "paper"), point_counts: tuple[int, ...] = (
        50000, 10000), frames: int = 2, reps: int = 2) -> list[dict[str, Any]]:
    """Inference benchmark, one dict per case (see ``fite avatar bench``).

    Per profile and point count: per-frame inference time, decoder FLOP/s as a fraction of the
    dense float32 matmul rate measured in the same run, posmap generation by gather vs
    rasterising again, and peak memory.
    """
    import resource

    results: list[dict[str, Any]] = []
    dev = resolve_device(None)
    rate = matmul_gflops(device=dev) * 1e9
    template = bench_clothed_template(max(point_counts))
    poses = torch.as_tensor(np.random.default_rng(0).normal(0, 0.2, (frames, 72)),
                            dtype=torch.float32)
    transl = torch.zeros(frames, 3)
    for prof in profiles:
        cfg = avatar_profile(prof)
        torch.manual_seed(0)
        nets = make_nets(cfg).to(dev).eval()
        pm_cfg = PosmapConfig(resolution=cfg.resolution)
        # posmaps: rasterising again for every frame vs the gather (batched over 8 frames)
        pm_poses = poses[:1].expand(8, -1).contiguous()
        t0 = time.perf_counter()
        again = PosmapRenderer(template, pm_cfg)
        again.posmaps(pm_poses[:1])
        raster_s = time.perf_counter() - t0
        st = SubjectState("bench", template, np.arange(template.num_points), pm_cfg, dev)
        st.renderer.posmaps(pm_poses)
        t0 = time.perf_counter()
        for _ in range(reps):
            st.renderer.posmaps(pm_poses)
        gather_s = (time.perf_counter() - t0) / reps / len(pm_poses)
        feats_all = torch.randn(st.num_points, GEOM_CHANNELS, device=dev) * 0.01
        for npts in point_counts:
            idx = torch.arange(min(npts, st.num_points), device=dev)
            with torch.inference_mode():
                decode_points(nets, st, feats_all, poses[:1].to(dev), transl[:1].to(dev), idx)
                t0 = time.perf_counter()
                for _ in range(reps):
                    decode_points(nets, st, feats_all, poses.to(dev), transl.to(dev), idx)
                total = (time.perf_counter() - t0) / reps / frames
                rows = torch.randn(frames * len(idx), nets.decoder.in_ch, device=dev)
                nets.decoder(rows)
                t0 = time.perf_counter()
                for _ in range(reps):
                    nets.decoder(rows)
                dec = (time.perf_counter() - t0) / reps
                pm = st.posmaps(poses.to(dev))
                t0 = time.perf_counter()
                for _ in range(reps):
                    for k, unet in enumerate(nets.unets):
                        unet(pm[:, k])
                unet_s = (time.perf_counter() - t0) / reps / frames
            flops = nets.decoder.flops_per_row() * frames * len(idx)
            if dev.type == "cuda":
                peak = torch.cuda.max_memory_allocated() / 2**20
            else:
                peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            results.append({
                "bench": "avatar", "profile": prof, "points": int(len(idx)),
                "device": dev.type, "resolution": cfg.resolution,
                "frame_s": round(total, 5), "unets_frame_s": round(unet_s, 5),
                "decoder_frame_s": round(dec / frames, 5),
                "decoder_gflops": round(flops / dec / 1e9, 2),
                "matmul_gflops": round(rate / 1e9, 2),
                "decoder_fraction_of_matmul": round(flops / dec / rate, 3),
                "posmap_gather_s": round(gather_s, 6), "posmap_raster_s": round(raster_s, 4),
                "posmap_speedup": round(raster_s / max(gather_s, 1e-9), 1),
                "peak_mem_mib": round(peak, 1),
            })
    return results


def bench_clothed_template(n_points: int) -> ClothedTemplate:
    """The open body as a template with ``n_points`` points (benchmarks time real sizes)."""
    return template_from_body(load_body("open"), n_points, seed=0)


def bench_animate(points: int = 10000, frames: int = 8, profile: str = "cpu"
                  ) -> dict[str, Any]:
    """Per-frame ``Avatar.pose`` (frame by frame, as Blender's frame handler calls it) on
    ``frames`` of the built-in walk, beside LBS of the same template points and the matmul
    rate. The avatar has the ``profile``'s networks with untrained weights (speed only)."""
    from fite_core.avatar.model import Avatar
    from fite_core.device import default_device
    from fite_core.eval.variants import lbs_pose_points
    from fite_core.motion.builtin import procedural_motion

    dev = default_device()
    cfg = avatar_profile(profile)
    template = bench_clothed_template(points)
    torch.manual_seed(0)
    nets = make_nets(cfg).to(dev)
    t0 = time.perf_counter()
    state = SubjectState("bench", template, np.arange(template.num_points),
                         PosmapConfig(resolution=cfg.resolution), dev)
    setup_s = time.perf_counter() - t0
    feats = torch.randn(state.num_points, GEOM_CHANNELS, device=dev) * 0.01
    avatar = Avatar(None, cfg, nets, [state], [feats], 0, dev)  # type: ignore[arg-type]
    seq = procedural_motion("walk", frames + 1)
    avatar.pose(seq.poses[:1], seq.transl[:1])  # warm-up
    t = time.perf_counter()
    for i in range(1, frames + 1):
        avatar.pose(seq.poses[i:i + 1], seq.transl[i:i + 1])
    pose_s = (time.perf_counter() - t) / frames
    idx = np.arange(template.num_points)
    lbs_pose_points(template, idx, seq.poses[:1], seq.transl[:1])
    t = time.perf_counter()
    for i in range(1, frames + 1):
        lbs_pose_points(template, idx, seq.poses[i:i + 1], seq.transl[i:i + 1])
    lbs_s = (time.perf_counter() - t) / frames
    return {"bench": "animate", "profile": profile, "device": dev.type,
            "points": int(template.num_points), "frames": frames,
            "resolution": cfg.resolution, "pose_frame_s": round(pose_s, 5),
            "fps": round(1.0 / pose_s, 2), "ref_lbs_frame_s": round(lbs_s, 6),
            "ratio_to_lbs": round(pose_s / max(lbs_s, 1e-9), 1),
            "setup_s": round(setup_s, 3)}
