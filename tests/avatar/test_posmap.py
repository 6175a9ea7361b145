"""Position maps: rasterising, the four views, what a pixel holds, the PNG."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fite_core.avatar.posmap import (
    PosmapConfig,
    PosmapRenderer,
    posmap_image,
    rasterize,
    save_posmap_png,
    view_rotations,
)
from fite_core.body.lbs import canonical_pose, relative_transforms, skin_points
from fite_core.errors import FiteError
from fite_core.template.package import template_from_body
from tests.helpers import procedural_body


@pytest.fixture(scope="module")
def renderer():
    tpl = template_from_body(procedural_body(), 400, seed=0)
    return PosmapRenderer(tpl, PosmapConfig(resolution=64))


def test_rasterize_coverage_and_depth_test():
    # a square made of two triangles covering columns/rows 2..9 (pixel centres inside)
    v = np.array([[2, 2, 0], [10, 2, 0], [10, 10, 0], [2, 10, 0]], dtype=float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    tri, bary = rasterize(v, f, 12, 12)
    assert (tri >= 0).sum() == 64
    assert set(np.unique(tri[tri >= 0])) == {0, 1}
    assert np.allclose(bary[tri >= 0].sum(-1), 1.0, atol=1e-6)
    # a nearer triangle in front of part of it wins the depth test, wherever it is drawn
    near = np.array([[0, 0, 1.0], [12, 0, 1.0], [0, 12, 1.0]])
    v2 = np.concatenate([v, near])
    for faces in (np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]]),
                  np.array([[4, 5, 6], [0, 1, 2], [0, 2, 3]])):
        tri2, _ = rasterize(v2, faces, 12, 12)
        front = int(np.nonzero((faces == 4).any(1))[0][0])
        assert tri2[0, 0] == front and tri2[3, 3] == front
        assert tri2[9, 9] != front and tri2[9, 9] >= 0


def test_view_rotations_orthonormal():
    r = view_rotations()
    assert r.shape == (4, 3, 3)
    assert np.allclose(r @ r.transpose(0, 2, 1), np.eye(3), atol=1e-12)


def test_pixel_holds_lbs_of_its_template_point(renderer):
    pose = torch.as_tensor(np.random.default_rng(1).normal(0, 0.3, 72), dtype=torch.float32)
    pm = renderer.posmaps(pose)
    assert pm.shape == (1, 4, 3, 64, 64)
    pix, pts, w = renderer.canonical_pixel_points()
    assert 0.05 < renderer.coverage() < 0.9
    p0 = pose.clone()
    p0[:3] = 0
    tpl = renderer.template
    t = relative_transforms(p0[None], torch.as_tensor(tpl.canonical_pose),
                            torch.as_tensor(tpl.body_joints), tpl.parents)
    ref = skin_points(torch.as_tensor(pts), torch.as_tensor(w), t)[0]
    got = pm[0].permute(0, 2, 3, 1).reshape(-1, 3)[torch.as_tensor(pix)]
    assert torch.allclose(got, ref, atol=1e-5)
    # background pixels are zero
    mask = np.zeros(4 * 64 * 64, bool)
    mask[pix] = True
    assert float(pm[0].permute(0, 2, 3, 1).reshape(-1, 3)[torch.as_tensor(~mask)].abs().max()) \
        == 0.0


def test_root_rotation_and_translation_change_no_posmap(renderer):
    pose = torch.as_tensor(np.random.default_rng(2).normal(0, 0.3, 72), dtype=torch.float32)
    other = pose.clone()
    other[:3] = torch.tensor([1.2, -0.4, 2.0])
    assert torch.equal(renderer.posmaps(pose), renderer.posmaps(other))
    assert not torch.equal(renderer.posmaps(pose), renderer.posmaps(torch.zeros(72)))


def test_projection_matches_rasterisation(renderer):
    """At the canonical pose a pixel holds its canonical point: sampling it at a template
    point's projected pixel gives that point back (to a pixel) wherever the point is seen."""
    tpl = renderer.template
    pm = renderer.posmaps(canonical_pose())[0]
    uv = torch.as_tensor(renderer.project(tpl.points))
    assert uv.shape == (4, tpl.num_points, 2) and float(uv.abs().max()) < 1.0
    s = F.grid_sample(pm, uv[:, None], mode="nearest", align_corners=False)[:, :, 0]
    d = (s.permute(0, 2, 1) - torch.as_tensor(tpl.points)[None]).norm(dim=2)
    pixel = 2.0 / renderer.scale / 64
    within = (d < 1.5 * pixel).float().mean(1)
    assert bool((within > 0.3).all()), within


def test_posmap_png(tmp_path, renderer):
    pm = renderer.posmaps(torch.zeros(72))[0]
    img = posmap_image(pm)
    assert img.shape == (64, 256, 3) and img.min() >= 0 and img.max() <= 1
    save_posmap_png(tmp_path / "pm.png", pm)
    import matplotlib.image

    back = matplotlib.image.imread(tmp_path / "pm.png")
    assert back.shape[:2] == (64, 256)
    with pytest.raises(FiteError):
        posmap_image(np.zeros((4, 2, 8, 8)))
