"""The CUDA code paths, against the CPU (marked ``cuda``; skipped where torch sees no GPU).

``tools/gpu_check.sh`` runs these on a GPU machine with ``pytest -m cuda``.
"""

import numpy as np
import pytest
import torch

pytestmark = [pytest.mark.cuda,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]

CUDA = torch.device("cuda")


def test_nearest_by_chunked_distances_matches_the_kd_tree():
    from fite_core.avatar.losses import nearest

    g = torch.Generator().manual_seed(0)
    src, dst = torch.rand(5000, 3, generator=g), torch.rand(7000, 3, generator=g)
    cpu = nearest(src, dst)
    gpu = nearest(src.to(CUDA), dst.to(CUDA), chunk=1024).cpu()
    # ties aside, the same neighbour: compare the distances
    d_cpu = (src - dst[cpu]).norm(dim=1)
    d_gpu = (src - dst[gpu]).norm(dim=1)
    torch.testing.assert_close(d_gpu, d_cpu, atol=1e-6, rtol=0)


def test_auto_precision_on_cuda_follows_the_device():
    from fite_core.device import resolve_precision

    want = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float32
    assert resolve_precision("auto", CUDA) == want


def test_stage_two_trains_and_poses_on_cuda_as_on_the_cpu(tiny_avatar, tmp_path):
    from fite_core.avatar.model import Avatar
    from fite_core.avatar.train import train_avatar
    from fite_core.data.subject import load_subject_frames
    from fite_core.runs import RunFolder

    t = tiny_avatar
    for dev in ("cpu", "cuda"):
        train_avatar([t.subject], [t.template], tmp_path / dev, t.config, device=dev,
                     progress=False)
    a = [r["loss"] for r in RunFolder(tmp_path / "cpu").step_records()]
    b = [r["loss"] for r in RunFolder(tmp_path / "cuda").step_records()]
    # cuDNN convolutions may run in TF32 (torch's default), so the curves agree loosely
    np.testing.assert_allclose(b, a, rtol=2e-2)

    test = load_subject_frames(t.subject, "test")
    pa, na = Avatar.load(t.run, device="cpu").pose(test.poses, test.transl)
    pb, nb = Avatar.load(t.run, device="cuda").pose(test.poses, test.transl)
    assert np.abs(pa - pb).max() < 1e-3  # metres
    assert float((na * nb).sum(-1).min()) > 0.995
    if torch.cuda.is_bf16_supported():
        pc, _ = Avatar.load(t.run, device="cuda", precision="bf16").pose(test.poses,
                                                                        test.transl)
        assert np.abs(pa - pc).max() < 2e-3  # metres


def test_stage_one_trains_on_cuda(tmp_path, open_body):
    from fite_core.runs import RunFolder
    from fite_core.template.config import profile_config
    from fite_core.template.train import train_template
    from tests.helpers import write_posed_subject

    subj = write_posed_subject(tmp_path / "subj", open_body, 2, 0, points=500)
    res = train_template(subj, tmp_path / "run", profile_config("tiny", eval_frames=0),
                         progress=False)
    assert res.step > 0
    assert torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)["step"] == res.step
    assert all(np.isfinite(r["loss"]) for r in RunFolder(tmp_path / "run").step_records())
