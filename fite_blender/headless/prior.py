"""The pretrained prior shipped in ``fite_core/assets/prior``: stage two trained jointly on
several synthetic outfits of the open body, each on its own body shape (paper A.6's model
"pretrained on other subjects"), from which ``fite scan avatar`` starts a new person.

``train_prior(work, out, recipe)`` runs the recipe's ``fite`` commands under ``work``
(skipping what is done): per subject ``synth`` -> ``template train`` -> ``template
extract``, then one joint ``avatar train`` of every subject not in ``recipe.exclude``, then
exports the run (:func:`fite_core.avatar.export.export_run`) with ``recipe.toml`` and the
licence notice. Everything it is made from is the project's own CC0 data.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from fite_blender.headless.steps import Step, run_steps
from fite_core.errors import FiteError
from fite_core.fileio import save_config

RECIPE_FILE = "recipe.toml"
NOTICE_FILE = "NOTICE.md"
NOTICE = """# The shipped prior: source and CC0 notice

This stage-two model was trained by this project only on its own data: the open default
body (`../open_body.npz`, derived from CC0 MakeHuman assets; see `../OPEN_BODY_NOTICE.md`)
in the shape-space shapes listed in `recipe.toml`, dressed in procedurally generated
garments (`fite_core.data.garments`) simulated with Blender's cloth solver by
`fite synth`. No scan, body model or motion of any other party went into it. It is dedicated
to the public domain under CC0 1.0 like the body it comes from.

Rebuild it with `fite prior train` (the recipe beside this file; `docs/design.md`).
"""


@dataclasses.dataclass
class PriorRecipe:
    """How the prior is made (saved beside it as ``recipe.toml``).

    ``subjects``: ``outfit`` or ``outfit:shape`` (a ``--shape`` value of ``fite synth``), one
    per subject, named by the outfit. ``exclude``: outfits left out of the joint training
    (their subjects are still made: leave-one-outfit-out evaluation). ``template_mesh_res``:
    the marching-cubes resolution of the subjects' template meshes (``fite template extract
    --mesh-res``). A prior uses its templates' points and bodies; their meshes only render
    its own subjects' posmaps, and at the ``cpu`` profile's 256 they take the prior over its
    25 MB (37.9 MB, docs/results.md).
    """

    subjects: tuple[str, ...] = ("dress", "skirt:height=0.65,weight=0.35",
                                 "gown:gender=0.2,height=0.55", "shirt:gender=0.85,muscle=0.7",
                                 "tight:weight=0.75,height=0.4")
    motions: tuple[str, ...] = ("walk", "run", "squat", "twist")
    holdout: str = "twist"
    frames: int = 36
    points: int = 20000
    seed: int = 0
    template_profile: str = "cpu"
    template_points: int = 20000
    template_mesh_res: int = 128
    avatar_profile: str = "draft"
    steps: int = 1200
    precision: str = "auto"
    exclude: tuple[str, ...] = ()

    def parsed(self) -> list[tuple[str, str]]:
        """``(outfit, shape)`` per subject (shape '' = the default body)."""
        out = []
        for item in self.subjects:
            outfit, _, shape = str(item).partition(":")
            out.append((outfit.strip(), shape.strip()))
        names = [o for o, _ in out]
        if len(set(names)) != len(names):
            raise FiteError("one subject per outfit", field="subjects", found=str(names))
        unknown = set(self.exclude) - set(names)
        if unknown:
            raise FiteError("--exclude names no subject of the recipe", field="exclude",
                            expected=f"some of {names}", found=str(sorted(unknown)))
        if len(set(names) - set(self.exclude)) == 0:
            raise FiteError("every subject is excluded", field="exclude", found=str(names))
        return out


def run_name(recipe: PriorRecipe) -> str:
    """The joint run's folder name under ``work`` (``prior_run`` or
    ``prior_run_without_skirt``...)."""
    return "prior_run" + "".join(f"_without_{o}" for o in sorted(recipe.exclude))


def prior_steps(work: Path, recipe: PriorRecipe) -> tuple[list[Step], Path, list[str]]:
    """The commands, the joint run folder and the subjects it trains on."""
    steps: list[Step] = []
    kept = []
    for outfit, shape in recipe.parsed():
        subject = work / outfit
        t_run, template = work / f"{outfit}.template_run", work / f"{outfit}.template.npz"
        synth = ["synth", "--outfit", outfit, "--motions", ",".join(recipe.motions),
                 "--holdout-motions", recipe.holdout, "--frames", str(recipe.frames),
                 "--points", str(recipe.points), "--seed", str(recipe.seed), "--out",
                 str(subject), "--quiet"]
        if shape:
            synth += ["--shape", shape]
        steps += [
            (f"synth_{outfit}", subject / "splits.toml", synth),
            (f"template_{outfit}_train", t_run / "done",
             ["template", "train", "--subject", str(subject), "--profile",
              recipe.template_profile, "--out", str(t_run), "--quiet"]),
            (f"extract_{outfit}", template,
             ["template", "extract", str(t_run), "--out", str(template), "--points",
              str(recipe.template_points), "--mesh-res", str(recipe.template_mesh_res)]),
        ]
        if outfit not in recipe.exclude:
            kept.append(outfit)
    a_run = work / run_name(recipe)
    steps.append(("avatar_train", a_run / "done",
                  ["avatar", "train", "--subjects", ",".join(str(work / o) for o in kept),
                   "--template", ",".join(str(work / f"{o}.template.npz") for o in kept),
                   "--profile", recipe.avatar_profile, "--steps", str(recipe.steps),
                   "--precision", recipe.precision, "--out", str(a_run), "--quiet"]))
    return steps, a_run, kept


def train_prior(work: Path, out: Path, recipe: PriorRecipe | None = None) -> dict[str, float]:
    """Build the prior under ``work`` and export it to ``out``; returns seconds per step
    run (steps found done are skipped) and ``total``."""
    from fite_core.avatar.export import export_run

    recipe = recipe or PriorRecipe()
    work.mkdir(parents=True, exist_ok=True)
    steps, a_run, _ = prior_steps(work, recipe)
    timings = run_steps(steps)

    def add_notice(folder: Path) -> None:
        save_config(recipe, folder / RECIPE_FILE)
        (folder / NOTICE_FILE).write_text(NOTICE, encoding="utf-8")

    t0 = time.perf_counter()
    export_run(a_run, out, add_notice)
    timings["export"] = round(time.perf_counter() - t0, 2)
    timings["total"] = round(sum(timings.values()), 2)
    return timings
