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


def bench_avatar(profiles: tuple[str, ...] = ("cpu", "paper"), point_counts: tuple[int, ...] = (
        50000, 10000), frames: int = 2, reps: int = 2,
        precisions: tuple[str, ...] = ("fp32", "bf16")) -> list[dict[str, Any]]:
    """Inference benchmark, one dict per profile, point count and precision (see ``fite
    avatar bench``).

    Each row: per-frame inference time, the U-Nets' and the decoder's share, the decoder's
    FLOP/s as a fraction of a dense matmul of its layers' shape (``rows x 256 x 256``) in
    the same precision, measured in the same run (both rates are in every row), the time
    and the largest point difference (mm) against float32 in the same run, posmap
    generation by gather vs rasterising again, and peak memory.
    """
    import resource

    from fite_core.device import precision_name, resolve_precision

    results: list[dict[str, Any]] = []
    dev = resolve_device(None)
    dtypes = [resolve_precision(p, dev) for p in precisions]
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
            n_rows = frames * len(idx)
            rates = {precision_name(d): matmul_gflops(device=dev, dtype=d, reps=3,
                                                      shape=(n_rows, 256, 256)) * 1e9
                     for d in {torch.float32, *dtypes}}
            ref_points, ref_s = None, None
            for dtype in sorted(set(dtypes) | {torch.float32}, key=lambda d: d != torch.float32):
                row = _bench_case(nets, st, feats_all, poses.to(dev), transl.to(dev), idx,
                                  dtype, reps)
                if dtype == torch.float32:
                    ref_points, ref_s = row.pop("points_out"), row["frame_s"]
                    if torch.float32 not in dtypes:
                        continue
                else:
                    pts = row.pop("points_out")
                    row["max_point_diff_mm_vs_fp32"] = round(
                        float((pts - ref_points).norm(dim=-1).max()) * 1000, 4)
                    row["frame_s_ratio_to_fp32"] = round(row["frame_s"] / ref_s, 3)
                name = precision_name(dtype)
                flops = nets.decoder.flops_per_row() * n_rows
                dec_rate = flops / row.pop("decoder_s")
                if dev.type == "cuda":
                    peak = torch.cuda.max_memory_allocated() / 2**20
                else:
                    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
                results.append({
                    "bench": "avatar", "profile": prof, "points": int(len(idx)),
                    "device": dev.type, "precision": name, "resolution": cfg.resolution,
                    **row,
                    "decoder_gflops": round(dec_rate / 1e9, 2),
                    "matmul_fp32_gflops": round(rates["fp32"] / 1e9, 2),
                    "matmul_bf16_gflops": round(rates["bf16"] / 1e9, 2) if "bf16" in rates
                    else None,
                    "decoder_fraction_of_matmul": round(dec_rate / rates[name], 3),
                    "posmap_gather_s": round(gather_s, 6),
                    "posmap_raster_s": round(raster_s, 4),
                    "posmap_speedup": round(raster_s / max(gather_s, 1e-9), 1),
                    "peak_mem_mib": round(peak, 1),
                })
    return results


def _bench_case(nets: Any, st: SubjectState, feats: torch.Tensor, poses: torch.Tensor,
                transl: torch.Tensor, idx: torch.Tensor, dtype: torch.dtype, reps: int
                ) -> dict[str, Any]:
    """One precision's timings: the whole decode per frame, the U-Nets per frame, the
    decoder alone on the same rows (seconds for all frames), and the points it made."""
    frames = poses.shape[0]
    with torch.inference_mode():
        out = decode_points(nets, st, feats, poses, transl, idx, dtype=dtype)  # warm-up
        t0 = time.perf_counter()
        for _ in range(reps):
            out = decode_points(nets, st, feats, poses, transl, idx, dtype=dtype)
        total = (time.perf_counter() - t0) / reps / frames
        rows = torch.randn(frames * len(idx), nets.decoder.in_ch, device=poses.device)
        step = 8192 if dtype != torch.float32 else 1 << 17
        nets.decoder.infer(rows[:step], dtype)
        t0 = time.perf_counter()
        for _ in range(reps):
            for i in range(0, rows.shape[0], step):
                nets.decoder.infer(rows[i:i + step], dtype)
        dec = (time.perf_counter() - t0) / reps
        pm = st.posmaps(poses)
        t0 = time.perf_counter()
        for _ in range(reps):
            with torch.autocast(poses.device.type, dtype=dtype,
                                enabled=dtype != torch.float32):
                for k, unet in enumerate(nets.unets):
                    unet(pm[:, k])
        unet_s = (time.perf_counter() - t0) / reps / frames
    return {"frame_s": round(total, 5), "unets_frame_s": round(unet_s, 5),
            "decoder_frame_s": round(dec / frames, 5), "decoder_s": dec,
            "points_out": out["points"].float().cpu()}


def bench_avatar_training(profile: str = "cpu", points: int = 8000, steps: int = 3,
                          precisions: tuple[str, ...] = ("fp32", "bf16")
                          ) -> list[dict[str, Any]]:
    """Stage-two training steps per second (forward, the losses, backward, Adam) of
    ``profile``'s networks on ``points`` template points against random scan points, one
    row per precision, float32's first: each bf16 row has its speed-up over float32 measured
    in the same run."""
    from fite_core.avatar.losses import batch_loss
    from fite_core.device import precision_name, resolve_precision

    dev = resolve_device(None)
    cfg = avatar_profile(profile)
    template = bench_clothed_template(points)
    st = SubjectState("bench", template, np.arange(template.num_points),
                      PosmapConfig(resolution=cfg.resolution), dev)
    rng = np.random.default_rng(0)
    b = cfg.batch_size
    poses = torch.as_tensor(rng.normal(0, 0.2, (b, 72)), dtype=torch.float32, device=dev)
    transl = torch.zeros(b, 3, device=dev)
    gt = torch.as_tensor(np.asarray(template.points, np.float32)[None].repeat(b, 0),
                         device=dev) + 0.01 * torch.randn(b, points, 3, device=dev)
    gt_n = torch.nn.functional.normalize(torch.randn(b, points, 3, device=dev), dim=-1)
    rows: list[dict[str, Any]] = []
    base = None
    for name in sorted(set(precisions) | {"fp32"}, key=lambda p: p != "fp32"):
        dtype = resolve_precision(name, dev)
        torch.manual_seed(0)
        nets = make_nets(cfg).to(dev).train()
        feats = torch.nn.Parameter(torch.randn(points, GEOM_CHANNELS, device=dev) * 0.01)
        opt = torch.optim.Adam([*nets.parameters(), feats], lr=1e-4)

        def step(nets: Any = nets, feats: torch.Tensor = feats, opt: Any = opt,
                 dtype: torch.dtype = dtype) -> float:
            out = decode_points(nets, st, feats, poses, transl, dtype=dtype)
            loss, _ = batch_loss(cfg, out, feats, gt, gt_n, 1.0)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            return float(loss.detach())

        step()  # warm-up
        t0 = time.perf_counter()
        for _ in range(steps):
            loss = step()
        per_s = steps / (time.perf_counter() - t0)
        if name == "fp32":
            base = per_s
        if name in precisions:
            rows.append({"bench": "avatar_train", "profile": profile, "points": points,
                         "batch": b, "resolution": cfg.resolution, "device": dev.type,
                         "precision": precision_name(dtype), "steps_per_s": round(per_s, 3),
                         "speedup_vs_fp32": round(per_s / base, 2) if base else None,
                         "loss": round(loss, 4)})
    return rows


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
