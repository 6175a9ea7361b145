"""Which skinning field a stage-one run poses with, by name or path.

``TemplateTrainConfig.field`` is ``diffused`` (``RUN/field.npz``, built the first time),
``nearest`` (FITE-NS: :class:`~fite_core.skinning.nearest.NearestPointField`), ``learned``
(FITE-LS: trained jointly by :func:`fite_core.template.train_ls.train_template_ls` and saved
in the run) or the path of a field ``.npz``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fite_core.body.model import BodyModel
from fite_core.errors import FiteError
from fite_core.fileio import read_toml
from fite_core.runs import CONFIG_FILE
from fite_core.skinning.deformer import check_field_body

FIELD_FILE = "field.npz"
FIELD_CHOICES: tuple[str, ...] = ("diffused", "nearest", "learned")
"""Named skinning fields of a run; any other value is the path of a field ``.npz``."""


def run_field_spec(run_dir: str | Path, field_path: str | Path | None = None) -> str:
    """The field a run uses: ``field_path`` if given, else the run's saved ``field``, else
    ``diffused``."""
    if field_path is not None:
        return str(field_path)
    cfg_path = Path(run_dir) / CONFIG_FILE
    if cfg_path.exists():
        return str(read_toml(cfg_path).get("field", "diffused"))
    return "diffused"


def resolve_field(body: BodyModel, run_dir: str | Path, spec: str, progress: bool = True,
                  resolution: int = 96) -> tuple[Any, Path | None]:
    """The skinning field named by ``spec`` (see :data:`FIELD_CHOICES`) for ``run_dir``; a
    diffused field built here has ``resolution`` nodes per axis.

    Returns ``(field, path or None)``; refuses another body's field.
    """
    from fite_core.skinning.diffused import (
        DiffusedFieldConfig,
        SkinningField,
        build_diffused_field,
    )
    from fite_core.skinning.learned import SKINNING_FIELD_FILE, load_learned_field
    from fite_core.skinning.nearest import NearestPointField

    run = Path(run_dir)
    if spec == "nearest":
        return NearestPointField(body), None
    if spec == "learned":
        path = run / SKINNING_FIELD_FILE
        if not path.exists():
            raise FiteError("the learned skinning field of the run is missing (train first)",
                            path=path)
        field: Any = load_learned_field(run, body=body)
    elif spec == "diffused":
        path = run / FIELD_FILE
        if path.exists():
            field = SkinningField.load(path, body=body)
        else:
            coarsest = min(DiffusedFieldConfig.coarsest, max(4, resolution // 2))
            field = build_diffused_field(body, DiffusedFieldConfig(resolution=resolution,
                                                                   coarsest=coarsest),
                                         progress=progress)
            field.save(path)
    else:
        path = Path(spec)
        if not path.exists():
            raise FiteError("skinning field not found", path=path,
                            expected=f"one of {list(FIELD_CHOICES)} or a field .npz",
                            found=spec)
        field = SkinningField.load(path, body=body)
    check_field_body(field, body, path)
    return field, path


def load_or_build_field(body: BodyModel, run_dir: str | Path, field_path: str | Path | None,
                        progress: bool = True) -> tuple[Any, Path | None]:
    """The skinning field of a run: ``field_path`` (a name of :data:`FIELD_CHOICES` or a
    path) if given, else the one the run was trained with. Refuses another body's field."""
    cfg_path = Path(run_dir) / CONFIG_FILE
    resolution = int(read_toml(cfg_path).get("field_resolution", 96)) if cfg_path.exists() \
        else 96
    return resolve_field(body, run_dir, run_field_spec(run_dir, field_path), progress,
                         resolution)


def field_spec_text(spec: str | Path) -> str:
    """A field spec as stored in the config: names as they are, paths made absolute."""
    text = str(spec)
    return text if text in FIELD_CHOICES else str(Path(text).resolve())
