"""``fite template``: train, extract, inspect, evaluate and benchmark the implicit template."""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fite_core.cli.common import print_json
from fite_core.errors import FiteError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("template", help="stage one: the implicit clothed template")
    tsub = p.add_subparsers(dest="template_command", metavar="ACTION")
    tsub.required = True

    t = tsub.add_parser("train", help="train (or resume) the implicit template of a subject")
    t.add_argument("--subject", required=True, help="subject folder (subject.toml, train/)")
    t.add_argument("--profile", default="cpu", choices=("cpu", "paper", "tiny"))
    t.add_argument("--out", required=True, help="run folder (resumed when it holds one)")
    t.add_argument("--field", default=None, help="skinning field .npz (default: build one)")
    t.add_argument("--steps", type=int, default=None, help="override the profile's iterations")
    t.add_argument("--max-frames", type=int, default=None, help="use at most N train frames")
    t.add_argument("--per-iteration-search", action="store_true",
                   help="search correspondences every iteration instead of caching them")
    t.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    t.add_argument("--quiet", action="store_true")
    t.add_argument("--json", action="store_true", help="print the result as one JSON line")
    t.set_defaults(func=_train)

    e = tsub.add_parser("extract", help="extract the clothed template package of a run")
    e.add_argument("run", help="run folder")
    e.add_argument("--out", required=True, help="template .npz to write")
    e.add_argument("--points", type=int, default=None, help="template points (default 50000)")
    e.add_argument("--cond", choices=("mean", "canonical"), default=None,
                   help="pose condition at extraction (default: the run's, 'mean')")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=_extract)

    i = tsub.add_parser("info", help="summarise a template package")
    i.add_argument("template", help="template .npz")
    i.add_argument("--json", action="store_true")
    i.set_defaults(func=_info)

    v = tsub.add_parser("eval", help="IoU and d_cham of a run or template on test frames")
    v.add_argument("target", help="run folder or template .npz")
    v.add_argument("--subject", required=True)
    v.add_argument("--split", default="test", choices=("train", "test"))
    v.add_argument("--max-frames", type=int, default=0)
    v.add_argument("--iou-points", type=int, default=5000, help="near-surface samples per frame")
    v.add_argument("--json", action="store_true")
    v.set_defaults(func=_eval)

    b = tsub.add_parser("bench", help="training and correspondence-search throughput")
    b.add_argument("--field", default=None, help="skinning field .npz (default: the diffused "
                   "field is not built; a smooth analytic stand-in is used)")
    b.add_argument("--steps", type=int, default=6)
    b.add_argument("--threads", type=int, default=1)
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=_bench)


def _out(args: argparse.Namespace, rec: dict[str, Any]) -> None:
    if getattr(args, "json", False):
        print_json(rec)
    else:
        for k, val in rec.items():
            print(f"{k}: {val}")


def _train(args: argparse.Namespace) -> int:
    from fite_core.implicit_train import (
        CONFIG_FILE,
        load_run_config,
        profile_config,
        train_template,
    )

    run = Path(args.out)
    over: dict[str, Any] = {}
    if args.steps is not None:
        over["steps"] = args.steps
    if args.max_frames is not None:
        over["max_train_frames"] = args.max_frames
    if args.per_iteration_search:
        over["cache_correspondences"] = False
    if args.threads is not None:
        over["threads"] = args.threads
    if (run / CONFIG_FILE).exists():
        cfg = load_run_config(run)
        if cfg.profile != args.profile:
            raise FiteError("the run folder was started with another profile",
                            path=run / CONFIG_FILE, field="profile", expected=cfg.profile,
                            found=args.profile)
        cfg = dataclasses.replace(cfg, **over)
    else:
        cfg = profile_config(args.profile, **over)
    res = train_template(args.subject, run, cfg, field_path=args.field, progress=not args.quiet)
    _out(args, {"run": str(res.run_dir), "step": res.step, "loss": res.loss, "iou": res.iou,
                "prep_s": round(res.prep_s, 2), "train_s": round(res.train_s, 2),
                **{k: v for k, v in res.stats.items()}})
    return 0


def _extract(args: argparse.Namespace) -> int:
    from fite_core.extract import extract_run, template_info

    tpl, stats = extract_run(args.run, args.out, n_points=args.points, cond_mode=args.cond)
    _out(args, {"out": str(args.out), **template_info(tpl), **stats})
    return 0


def _info(args: argparse.Namespace) -> int:
    from fite_core.extract import template_info
    from fite_core.template import ClothedTemplate

    _out(args, template_info(ClothedTemplate.load(args.template)))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from fite_core.extract import evaluate_template, extract_run
    from fite_core.implicit_train import (
        CHECKPOINT_FILE,
        eval_pools,
        load_or_build_field,
        load_trained_network,
        occupancy_iou,
    )
    from fite_core.scans import open_subject
    from fite_core.template import ClothedTemplate

    target = Path(args.target)
    subject = open_subject(args.subject)
    rec: dict[str, Any] = {"target": str(target)}
    if target.is_dir():
        if not (target / CHECKPOINT_FILE).exists():
            raise FiteError("not a run folder (no checkpoint)", path=target / CHECKPOINT_FILE)
        net, cfg, _ = load_trained_network(target)
        body = subject.load_body()
        field, _ = load_or_build_field(body, target, None, progress=False)
        pools = eval_pools(subject, body, field, cfg, target / "cache",
                           args.max_frames or 10_000, args.iou_points, args.split)
        rec["iou"] = occupancy_iou(net, pools, torch.device("cpu"))
        tpath = target / "template.npz"
        tpl = ClothedTemplate.load(tpath) if tpath.exists() else extract_run(target, tpath)[0]
    else:
        rec["iou"] = None
        tpl = ClothedTemplate.load(target)
    rec.update(evaluate_template(tpl, subject, args.split, args.max_frames))
    _out(args, rec)
    return 0


# ----------------------------------------------------------------------------- benchmark


def _matmul_gflops(n: int = 1024, reps: int = 5) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2.0 * n ** 3 * reps / (time.perf_counter() - t) / 1e9


def _bench(args: argparse.Namespace) -> int:
    from fite_core.body import load_body
    from fite_core.extract import blocked_fps, farthest_point_sampling
    from fite_core.implicit import (
        ALL_BONES,
        TRAIN_INIT_BONES,
        JointGaussianField,
        canonical_to_posed_transforms,
        pose_condition,
        search_correspondences,
    )
    from fite_core.implicit_train import FramePool, build_network, profile_config, train_step
    from fite_core.lbs import pose_body
    from fite_core.metrics import uniformity_cv
    from fite_core.scans import winding_numbers
    from fite_core.template import body_in_canonical_pose, sample_mesh_surface

    torch.set_num_threads(args.threads)
    body = load_body("open")
    if args.field:
        from fite_core.skinning import SkinningField

        field: Any = SkinningField.load(args.field, body=body)
        fname = "diffused"
    else:
        field, fname = JointGaussianField(body, 0.12), "joint-gaussian stand-in"
    gflops = _matmul_gflops()
    print_json({"case": "reference", "matmul_gflops": round(gflops, 1),
                "threads": args.threads, "field": fname})
    cfg = profile_config("cpu")
    rng = np.random.default_rng(0)
    pools = []
    for f in range(4):
        pose = np.zeros(72, np.float32)
        pose[3:] = rng.normal(0, 0.15, 69)
        posed = pose_body(body, pose[None]).vertices[0].numpy()
        pts, _, _ = sample_mesh_surface(posed, body.faces, 3000, seed=f)
        pts = pts + rng.normal(0, cfg.sigma, pts.shape).astype(np.float32)
        occ = (winding_numbers(posed, body.faces, pts) > 0.5).astype(np.float32)
        tfs = canonical_to_posed_transforms(body, pose)[0]
        pools.append(FramePool(f"b{f}", torch.as_tensor(pts), torch.as_tensor(occ),
                               pose_condition(pose), tfs, torch.zeros(3)))
    # correspondence search throughput
    for name, bones in (("train_bones", TRAIN_INIT_BONES), ("all_bones", ALL_BONES)):
        p = pools[0]
        t = time.perf_counter()
        c = search_correspondences(field, p.points, p.tfs, p.transl, bones, cfg.search())
        dt = time.perf_counter() - t
        print_json({"case": f"broyden_{name}", "points": int(len(p.points)),
                    "candidates": len(bones), "seconds": round(dt, 3),
                    "points_per_s": round(len(p.points) / dt, 1),
                    "solves_per_s": round(len(p.points) * len(bones) / dt, 1),
                    "valid_fraction": round(float(c.valid.any(1).float().mean()), 4),
                    "roots_per_point": round(float(c.valid.sum(1).float().mean()), 3),
                    "steps": c.steps})
    # training iterations/s: cached correspondences vs a search every iteration
    cached = []
    for p in pools:
        c = search_correspondences(field, p.points, p.tfs, p.transl, TRAIN_INIT_BONES,
                                   cfg.search())
        cached.append(dataclasses.replace(p, xc=c.xc, valid=c.valid))
    rates = {}
    for mode, pl in (("cached", cached), ("per_iteration", pools)):
        net = build_network(cfg, body)
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
        train_step(net, opt, pl, cfg, 0, field, TRAIN_INIT_BONES, torch.device("cpu"))
        t = time.perf_counter()
        for s in range(1, args.steps + 1):
            train_step(net, opt, pl, cfg, s, field, TRAIN_INIT_BONES, torch.device("cpu"))
        rates[mode] = args.steps / (time.perf_counter() - t)
    print_json({"case": "train_iterations", "profile": "cpu", "batch_frames": cfg.batch_frames,
                "points_per_frame": cfg.points_per_frame, "width": cfg.width,
                "depth": cfg.depth, "its_per_s_cached": round(rates["cached"], 3),
                "its_per_s_per_iteration_search": round(rates["per_iteration"], 3),
                "speedup": round(rates["cached"] / rates["per_iteration"], 2)})
    # farthest-point sampling
    canon = body_in_canonical_pose(body)
    for n, exact in ((5000, True), (50000, False)):
        cand, _, _ = sample_mesh_surface(canon, body.faces, 4 * n, seed=1)
        ct = torch.as_tensor(cand)
        t = time.perf_counter()
        sel = blocked_fps(ct, n, blocks=max(1, min(256, n // 200)))
        tb = time.perf_counter() - t
        rec = {"case": "fps", "n": n, "candidates": 4 * n, "blocked_s": round(tb, 3),
               "blocked_cv": round(uniformity_cv(cand[sel.numpy()]), 4),
               "random_cv": round(uniformity_cv(cand[:n]), 4)}
        if exact:
            t = time.perf_counter()
            sel = farthest_point_sampling(ct, n)
            rec["exact_s"] = round(time.perf_counter() - t, 3)
            rec["exact_cv"] = round(uniformity_cv(cand[sel.numpy()]), 4)
        print_json(rec)
    return 0
