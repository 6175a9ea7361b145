"""``fite template``: train, extract, inspect, evaluate and benchmark the implicit template."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

import torch

from fite_core.cli.output import print_json
from fite_core.errors import FiteError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("template", help="stage one: the implicit clothed template")
    tsub = p.add_subparsers(dest="template_command", metavar="ACTION")
    tsub.required = True

    t = tsub.add_parser("train", help="train (or resume) the implicit template of a subject")
    t.add_argument("--subject", required=True, help="subject folder (subject.toml, train/)")
    t.add_argument("--profile", default="cpu", choices=("cpu", "paper", "tiny"))
    t.add_argument("--out", required=True, help="run folder (resumed when it holds one)")
    t.add_argument("--field", default=None, metavar="diffused|nearest|learned|PATH",
                   help="skinning field: 'diffused' (RUN/field.npz, built the first time; the "
                   "default), 'nearest' (FITE-NS), 'learned' (FITE-LS, trained jointly) or "
                   "the path of a field .npz")
    t.add_argument("--motions", default=None,
                   help="comma list of training motions to keep (frame-name prefixes)")
    t.add_argument("--steps", type=int, default=None, help="override the profile's iterations")
    t.add_argument("--max-frames", type=int, default=None, help="use at most N train frames")
    t.add_argument("--per-iteration-search", action="store_true",
                   help="search correspondences every iteration instead of caching them")
    t.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    t.add_argument("--seed", type=int, default=None,
                   help="seed of the samples, the network's start and the batches (default 0)")
    t.add_argument("--quiet", action="store_true")
    t.add_argument("--json", action="store_true", help="print the result as one JSON line")
    t.set_defaults(func=_train)

    e = tsub.add_parser("extract", help="extract the clothed template package of a run")
    e.add_argument("run", help="run folder")
    e.add_argument("--out", required=True, help="template .npz to write")
    e.add_argument("--points", type=int, default=None, help="template points (default 50000)")
    e.add_argument("--cond", choices=("mean", "canonical", "zero"), default=None,
                   help="pose condition at extraction (default: the run's, 'mean')")
    e.add_argument("--mesh-res", type=int, default=None,
                   help="the template mesh's marching-cubes cells per axis (default: the "
                        "run's extract.low_res; the points always come from extract.high_res)")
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
    from fite_core.runs import CONFIG_FILE
    from fite_core.template.config import load_run_config, profile_config
    from fite_core.template.fields import FIELD_CHOICES
    from fite_core.template.train import train_template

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
    if args.seed is not None:
        over["seed"] = args.seed
    if args.motions is not None:
        over["train_motions"] = tuple(m.strip() for m in args.motions.split(",") if m.strip())
    if args.field is not None:
        over["field"] = args.field if args.field in FIELD_CHOICES \
            else str(Path(args.field).resolve())
    if (run / CONFIG_FILE).exists():
        cfg = load_run_config(run)
        if cfg.profile != args.profile:
            raise FiteError("the run folder was started with another profile",
                            path=run / CONFIG_FILE, field="profile", expected=cfg.profile,
                            found=args.profile)
        cfg = dataclasses.replace(cfg, **over)
    else:
        cfg = profile_config(args.profile, **over)
    if cfg.field == "learned":
        from fite_core.skinning.learned import ls_profile_config
        from fite_core.template.train_ls import train_template_ls

        ls = train_template_ls(args.subject, run, cfg, ls_profile_config(
            cfg.profile if cfg.profile in ("cpu", "paper", "tiny") else "cpu"),
            progress=not args.quiet)
        _out(args, {"run": str(ls["run_dir"]), "field": "learned", "step": ls["step"],
                    "loss": ls["loss"], "prep_s": round(ls["prep_s"], 2),
                    "train_s": round(ls["train_s"], 2)})
        return 0
    res = train_template(args.subject, run, cfg, progress=not args.quiet)
    _out(args, {"run": str(res.run_dir), "field": cfg.field, "step": res.step, "loss": res.loss,
                "iou": res.iou, "prep_s": round(res.prep_s, 2),
                "train_s": round(res.train_s, 2), **{k: v for k, v in res.stats.items()}})
    return 0


def _extract(args: argparse.Namespace) -> int:
    from fite_core.template.extract import extract_run, template_info

    tpl, stats = extract_run(args.run, args.out, n_points=args.points, cond_mode=args.cond,
                             mesh_res=args.mesh_res)
    _out(args, {"out": str(args.out), **template_info(tpl), **stats})
    return 0


def _info(args: argparse.Namespace) -> int:
    from fite_core.template.extract import template_info
    from fite_core.template.package import ClothedTemplate

    _out(args, template_info(ClothedTemplate.load(args.template)))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from fite_core.data.subject import open_subject
    from fite_core.eval.template import evaluate_template
    from fite_core.runs import CHECKPOINT_FILE
    from fite_core.template.extract import extract_run
    from fite_core.template.fields import load_or_build_field
    from fite_core.template.package import ClothedTemplate
    from fite_core.template.samples import eval_pools
    from fite_core.template.train import load_trained_network, occupancy_iou

    target = Path(args.target)
    subject = open_subject(args.subject)
    rec: dict[str, Any] = {"target": str(target)}
    if target.is_dir():
        if not (target / CHECKPOINT_FILE).exists():
            raise FiteError("not a run folder (no checkpoint)", path=target / CHECKPOINT_FILE)
        net, cfg, _ = load_trained_network(target)
        body = subject.load_body()
        field, _ = load_or_build_field(body, target, None, progress=False)
        pools = eval_pools(subject, body, field, cfg.search, cfg.samples, cfg.seed,
                           target / "cache",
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


def _bench(args: argparse.Namespace) -> int:
    from fite_core.bench.template import bench_template

    for row in bench_template(field_path=args.field, steps=args.steps, threads=args.threads):
        _out(args, row) if not args.json else print_json(row)
    return 0
