"""Shared test settings and fixtures.

Torch runs on one thread so parallel test runs stay predictable. Session fixtures, built once
and shared read-only by every test that asks: ``open_body`` (the shipped body) and
``tiny_avatar`` (a trained tiny-profile stage-two run, :class:`tests.helpers.TinyAvatar`).
A test that changes what it gets copies it first.
"""

import os

import pytest
import torch

from tests.helpers import TinyAvatar, procedural_body, write_posed_subject

os.environ.setdefault("OMP_NUM_THREADS", "1")
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def open_body():
    from fite_core.body.files import load_body

    return load_body("open")


@pytest.fixture(scope="session")
def tiny_avatar(tmp_path_factory) -> TinyAvatar:
    """The tiny profile trained on the procedural body: a 400-point template from the body,
    a subject of 4 + 2 posed frames whose scans are pushed 1 cm out along the normals."""
    from fite_core.avatar.config import profile_config
    from fite_core.avatar.train import train_avatar
    from fite_core.template.package import template_from_body

    root = tmp_path_factory.mktemp("tiny_avatar")
    body = procedural_body(subdivisions=2)
    template_from_body(body, 400, seed=0).save(root / "tpl.npz")
    subject = write_posed_subject(root / "toy", body, 4, 2, points=500, offset=0.01,
                                  save_body=True)
    cfg = profile_config("tiny")
    train_avatar([subject], [root / "tpl.npz"], root / "run", cfg, progress=False)
    return TinyAvatar(root, body, root / "tpl.npz", subject, cfg, root / "run")
