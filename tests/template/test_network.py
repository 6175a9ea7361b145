"""Stage one's occupancy network with its feature grid."""

import dataclasses

import torch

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
