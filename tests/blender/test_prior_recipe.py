"""``fite prior train``'s recipe: the commands it runs, leaving an outfit out, bad recipes.
(No Blender: the recipe only lists ``fite`` commands.)"""

from pathlib import Path

import pytest

from fite_blender.headless.prior import PriorRecipe, prior_steps, run_name
from fite_core.errors import FiteError


def test_steps_make_every_subject_and_train_the_kept_ones_jointly(tmp_path):
    recipe = PriorRecipe(subjects=("dress", "skirt:height=0.6"), exclude=("skirt",))
    steps, run, kept = prior_steps(tmp_path, recipe)
    names = [s[0] for s in steps]
    assert names == ["synth_dress", "template_dress_train", "extract_dress", "synth_skirt",
                     "template_skirt_train", "extract_skirt", "avatar_train"]
    synth_skirt = dict(zip(names, steps, strict=True))["synth_skirt"][2]
    assert synth_skirt[synth_skirt.index("--shape") + 1] == "height=0.6"
    train = steps[-1][2]
    assert train[train.index("--subjects") + 1] == str(tmp_path / "dress")
    assert kept == ["dress"] and run == tmp_path / "prior_run_without_skirt"
    assert steps[-1][1] == run / "done"
    extract = dict(zip(names, steps, strict=True))["extract_dress"][2]
    assert extract[extract.index("--mesh-res") + 1] == "128"
    assert run_name(PriorRecipe()) == "prior_run"


@pytest.mark.parametrize("recipe, message", [
    (PriorRecipe(subjects=("dress", "dress:height=0.6")), "one subject per outfit"),
    (PriorRecipe(subjects=("dress",), exclude=("gown",)), "names no subject"),
    (PriorRecipe(subjects=("dress",), exclude=("dress",)), "every subject is excluded"),
])
def test_bad_recipes_are_refused(recipe, message):
    with pytest.raises(FiteError, match=message):
        prior_steps(Path("/nonexistent"), recipe)
