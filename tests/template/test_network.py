"""Stage one's occupancy network with its feature grid."""

import dataclasses

import pytest
import torch

from fite_core.errors import FiteError
from fite_core.template.network import NetworkConfig, OccupancyNetwork


def test_feature_grid_network_learns_a_shape_and_starts_as_the_sphere():
    torch.manual_seed(0)
    cfg = NetworkConfig(width=32, depth=3, skip_layer=1, weight_norm=False, grid_res=8,
                        grid_levels=2, grid_channels=4)
    net = OccupancyNetwork(cfg)
    plain = OccupancyNetwork(dataclasses.replace(cfg, grid_res=0))
    x = torch.rand(2000, 3) * 2 - 1
    cond = torch.zeros(69)
    # zero grids: the features vanish and the initial shape is the geometric-init sphere
    # (approximately so at this small width), as without a grid
    assert torch.count_nonzero(net.grid_features(x)) == 0
    r = x.norm(dim=-1)
    far = (r - 0.5).abs() > 0.1
    for n in (net, plain):
        inside = n(x, cond) > 0
        assert (inside == (r < 0.5))[far].float().mean() > 0.85
    # a box is learned, with the grid at its own learning rate
    groups = net.param_groups(1e-3)
    assert [g["lr_mult"] for g in groups] == [1.0, cfg.grid_lr_mult]
    opt = torch.optim.Adam(groups)
    target = ((x.abs() < torch.tensor([0.7, 0.3, 0.4])).all(-1)).float()
    for _ in range(150):
        loss = torch.nn.functional.binary_cross_entropy_with_logits(net(x, cond), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    acc = ((net(x, cond) > 0).float() == target).float().mean()
    assert acc > 0.9
    assert torch.count_nonzero(net.grid_features(x)) > 0
    assert float(net.grid_smoothness().detach()) > 0.0


def test_condition_subspace_drops_the_directions_the_training_poses_did_not_take():
    torch.manual_seed(0)
    net = OccupancyNetwork(NetworkConfig(width=16, depth=2, skip_layer=1, weight_norm=False))
    # before any subspace is set the condition is used whole
    c = torch.rand(69)
    assert torch.equal(net.embed(c), net.cond_embed(c))
    # training conditions spread along directions 0 and 5, and barely along 9 (5e-6 of the
    # variance: dropped at the default 0.999); the three sequences are orthogonal
    seqs, _ = torch.linalg.qr(torch.cat([torch.ones(20, 1), torch.rand(20, 3)], 1))
    conds = torch.full((69,), 0.1).repeat(20, 1)
    conds[:, 0] += 2.0 * seqs[:, 1]
    conds[:, 5] += 1.0 * seqs[:, 2]
    conds[:, 9] += 5e-3 * seqs[:, 3]
    assert net.set_condition_subspace(conds) == 2
    mean = conds.mean(0)
    # a condition inside the subspace is embedded as it is
    inside = mean.clone()
    inside[0] += 0.7
    inside[5] -= 0.2
    assert torch.allclose(net.embed(inside), net.cond_embed(inside), atol=1e-5)
    # a move along any other direction does not change the embedding
    away = inside.clone()
    away[[9, 30, 68]] += torch.tensor([0.4, -0.8, 1.0])
    assert torch.allclose(net.embed(away), net.embed(inside), atol=1e-5)
    assert not torch.allclose(net.cond_embed(away), net.cond_embed(inside), atol=1e-3)
    # and the subspace travels in the state dict
    other = OccupancyNetwork(net.config)
    other.load_state_dict(net.state_dict())
    assert torch.allclose(other.cond_projector, net.cond_projector)


def test_condition_subspace_of_one_pose_and_of_a_full_variance_and_old_checkpoints():
    torch.manual_seed(0)
    cfg = NetworkConfig(width=16, depth=2, skip_layer=1, weight_norm=False)
    net = OccupancyNetwork(cfg)
    pose = torch.rand(69)
    # one training pose: every condition becomes that pose's
    assert net.set_condition_subspace(pose.repeat(3, 1)) == 0
    assert torch.allclose(net.embed(torch.rand(4, 69)), net.cond_embed(pose).expand(4, -1),
                          atol=1e-6)
    # cond_variance 1.0 keeps every direction
    full = OccupancyNetwork(dataclasses.replace(cfg, cond_variance=1.0))
    assert full.set_condition_subspace(torch.rand(5, 69)) == 69
    c = torch.rand(69)
    assert torch.allclose(full.embed(c), full.cond_embed(c), atol=1e-6)
    # a checkpoint saved without the subspace loads with the full condition it was trained on
    state = {k: v for k, v in net.state_dict().items()
             if k not in ("cond_mean", "cond_projector")}
    old = OccupancyNetwork(cfg)
    old.set_condition_subspace(pose.repeat(3, 1))
    old.load_state_dict(state)
    assert torch.equal(old.cond_projector, torch.eye(69))
    assert torch.allclose(old.embed(c), net.cond_embed(c))


@pytest.mark.parametrize("value", [0.0, -0.5, 1.5])
def test_a_condition_variance_out_of_range_is_refused_naming_the_field(value):
    """Refused when the config is made (a profile override, a run's config.toml), before any
    sampling."""
    from fite_core.template.config import profile_config

    with pytest.raises(FiteError, match="cond_variance") as err:
        NetworkConfig(width=16, depth=2, skip_layer=1, cond_variance=value)
    assert str(value) in str(err.value)
    with pytest.raises(FiteError, match="cond_variance"):
        profile_config("tiny", network={"cond_variance": value})
