"""Decoding output points: the LBS-posed template plus rotated residuals."""

import math

import numpy as np
import torch

from fite_core.avatar.decode import SubjectState, decode_points, lbs_template
from fite_core.avatar.networks import make_nets
from fite_core.avatar.posmap import PosmapConfig
from fite_core.body.lbs import relative_transforms, skin_points
from fite_core.template.package import ClothedTemplate


def test_output_point_formula(tiny_avatar):
    """With zero residuals and corrections the output is the LBS-posed template; residuals
    are rotated by the per-point LBS rotation; transl is added; the root rotates rigidly."""
    tpl_path = tiny_avatar.template
    tpl = ClothedTemplate.load(tpl_path)
    cfg = tiny_avatar.config
    torch.manual_seed(0)
    nets = make_nets(cfg).eval()
    st = SubjectState("t", tpl, np.arange(tpl.num_points), PosmapConfig(cfg.resolution),
                      torch.device("cpu"))
    feats = torch.randn(st.num_points, 64) * 0.01
    poses = torch.as_tensor(np.random.default_rng(0).normal(0, 0.3, (2, 72)),
                            dtype=torch.float32)
    transl = torch.tensor([[0.1, 0.2, 0.3], [0.0, -1.0, 0.5]])
    with torch.no_grad():
        nets.correction.linears[-1].weight.zero_()
        nets.correction.linears[-1].bias.zero_()
        nets.decoder.head_w2[0].zero_()
        nets.decoder.head_b2[0].zero_()
        nets.decoder.head_b2[0, 0, 1] = 1.0  # r = (0, 1, 0) -> 0.01 R e_y
        out = decode_points(nets, st, feats, poses, transl)
        t = relative_transforms(poses, torch.as_tensor(tpl.canonical_pose),
                                torch.as_tensor(tpl.body_joints), tpl.parents)
        base = skin_points(torch.as_tensor(tpl.points), torch.as_tensor(tpl.point_weights), t,
                           transl)
        tip = skin_points(torch.as_tensor(tpl.points) + torch.tensor([0.0, 0.01, 0.0]),
                          torch.as_tensor(tpl.point_weights), t, transl)
        assert torch.allclose(out["points"], tip, atol=1e-5)
        lbs_p, _ = lbs_template(st, poses, transl)
        assert torch.allclose(lbs_p, base, atol=1e-5)
        # root rotation rotates the whole output about the root joint
        rot_pose = poses.clone()
        rot_pose[:, :3] = torch.tensor([0.0, math.pi / 2, 0.0])
        zero_root = poses.clone()
        zero_root[:, :3] = 0
        a = decode_points(nets, st, feats, rot_pose, torch.zeros(2, 3))["points"]
        b = decode_points(nets, st, feats, zero_root, torch.zeros(2, 3))["points"]
        j0 = torch.as_tensor(tpl.body_joints[0])
        ry = torch.tensor([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
        assert torch.allclose(a, (b - j0) @ ry.T + j0, atol=1e-4)
