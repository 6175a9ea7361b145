"""FITE-NS's skinning field: the nearest body vertex's weights, with no gradient."""

import torch

from fite_core.body.lbs import body_in_canonical_pose
from fite_core.skinning.nearest import NearestPointField
from tests.helpers import sphere_body


def test_nearest_point_field():
    body = sphere_body()
    nn = NearestPointField(body)
    canon = torch.from_numpy(body_in_canonical_pose(body))
    assert torch.equal(nn.query(canon), torch.from_numpy(body.weights))
    assert nn.query(canon[None].expand(2, -1, -1)).shape == (2, body.num_vertices, 24)
    p = (canon[:10] * 1.3).requires_grad_(True)
    nn.query(p).sum().backward()
    assert p.grad is not None and float(p.grad.abs().max()) == 0.0
    w, j = nn.query_with_grad(canon[:7])
    assert w.shape == (7, 24) and j.shape == (7, 24, 3)
    assert nn.body_id == body.fingerprint()
