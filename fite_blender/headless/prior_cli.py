"""``fite prior train``: rebuild the pretrained prior that ``fite scan avatar`` starts from.

    fite prior train                              # -> fite_core/assets/prior (the shipped one)
    fite prior train --exclude skirt --out runs/prior_no_skirt   # leave one outfit out
    fite prior train --recipe my_recipe.toml      # other outfits, shapes, steps

Synthesises each subject with Blender cloth (``fite synth``), trains its stage-one template,
then trains stage two jointly on all of them; steps whose output is in ``--work`` are reused.
Prints one JSON line: the seconds of every step it ran.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("prior", help="the pretrained prior for scan avatars (train)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    psub = p.add_subparsers(dest="prior_command", metavar="SUBCOMMAND")
    psub.required = True
    t = psub.add_parser("train", help="rebuild the prior from synthetic subjects",
                        description=__doc__,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    t.add_argument("--work", type=Path, default=Path("runs/prior"),
                   help="work folder (subjects, templates, the joint run; reused)")
    t.add_argument("--out", type=Path, default=None,
                   help="where the prior goes (default: fite_core/assets/prior)")
    t.add_argument("--recipe", type=Path, default=None, help="a PriorRecipe TOML")
    t.add_argument("--exclude", default="", help="outfits to leave out, comma-separated")
    t.add_argument("--steps", type=int, default=None, help="joint stage-two steps")
    t.set_defaults(func=_train)


def _train(args: argparse.Namespace) -> int:
    import dataclasses

    from fite_blender.headless.prior import PriorRecipe, train_prior
    from fite_core.avatar.model import shipped_prior_dir
    from fite_core.cli.output import print_json
    from fite_core.fileio import load_config

    recipe = load_config(PriorRecipe, args.recipe) if args.recipe else PriorRecipe()
    if args.exclude:
        recipe = dataclasses.replace(recipe, exclude=tuple(
            s.strip() for s in args.exclude.split(",") if s.strip()))
    if args.steps is not None:
        recipe = dataclasses.replace(recipe, steps=int(args.steps))
    out = args.out or shipped_prior_dir()
    timings = train_prior(args.work, out, recipe)
    print_json({"prior": str(out), "seconds": timings})
    return 0
