"""Inference precision: the folded decoder, bfloat16 against float32, the precision names."""

from __future__ import annotations

import pytest
import torch

from fite_core.avatar.networks import Decoder
from fite_core.device import resolve_precision
from fite_core.errors import FiteError


def _trained_decoder() -> tuple[Decoder, torch.Tensor]:
    torch.manual_seed(0)
    dec = Decoder()
    x = torch.randn(2000, dec.in_ch)
    dec.train()
    with torch.no_grad():
        for _ in range(3):  # running statistics away from their initial values
            dec(x * 2.0 + 0.5)
    return dec.eval(), x


def test_folded_inference_equals_the_batch_norm_path_and_is_made_once():
    dec, x = _trained_decoder()
    with torch.enable_grad():
        ref_r, ref_n = dec(x)  # the training code path with the batch norms in eval mode
    with torch.inference_mode():
        r, n = dec(x)
    torch.testing.assert_close(r, ref_r.detach(), atol=2e-6, rtol=1e-5)
    torch.testing.assert_close(n, ref_n.detach(), atol=2e-6, rtol=1e-5)
    first = dec.folded(torch.float32)
    assert dec.folded(torch.float32) is first  # cached
    with torch.no_grad():
        dec.trunk[0].bias.add_(1.0)  # a changed parameter refolds
    assert dec.folded(torch.float32) is not first


def test_bfloat16_inference_is_close_to_float32():
    dec, x = _trained_decoder()
    with torch.inference_mode():
        r32, n32 = dec.infer(x, torch.float32)
        r16, n16 = dec.infer(x, torch.bfloat16)
    assert r16.dtype == torch.float32 and n16.dtype == torch.float32
    scale = r32.abs().mean()
    assert (r16 - r32).abs().max() < 0.1 * scale  # bf16 keeps 8 bits of mantissa
    assert (r16 - r32).abs().mean() < 0.01 * scale
    assert not torch.equal(r16, r32)  # it really ran in bfloat16


def test_precision_names():
    cpu = torch.device("cpu")
    assert resolve_precision("fp32", cpu) == torch.float32
    assert resolve_precision("bf16", cpu) == torch.bfloat16
    assert resolve_precision(None, cpu) == torch.float32
    assert resolve_precision("auto", cpu) in (torch.float32, torch.bfloat16)
    with pytest.raises(FiteError, match="precision"):
        resolve_precision("fp8", cpu)


def test_auto_follows_the_cpu_flags(tmp_path, monkeypatch):
    import fite_core.device as device

    info = tmp_path / "cpuinfo"
    info.write_text("processor : 0\nflags : fpu sse2 avx512f amx_bf16 amx_tile\n")
    assert "amx_bf16" in device.cpu_flags(info)
    assert device.cpu_flags(tmp_path / "missing") == set()
    cpu = torch.device("cpu")
    monkeypatch.setattr(device, "cpu_flags", lambda: {"avx2"})
    assert device.resolve_precision("auto", cpu) == torch.float32
    monkeypatch.setattr(device, "cpu_flags", lambda: {"avx512_bf16"})
    assert device.resolve_precision("auto", cpu) == torch.bfloat16


def test_an_avatar_in_bfloat16_poses_as_in_float32(tiny_avatar):
    import numpy as np

    from fite_core.avatar.model import Avatar
    from fite_core.motion.builtin import procedural_motion

    seq = procedural_motion("walk", 3)
    out = {}
    for name in ("fp32", "bf16"):
        av = Avatar.load(tiny_avatar.run, precision=name)
        assert av.dtype == resolve_precision(name, av.device)
        out[name] = av.pose(seq.poses, seq.transl)[0]
    diff = np.linalg.norm(out["bf16"] - out["fp32"], axis=-1)
    assert diff.max() < 1e-3  # metres: the offsets are centimetres, bf16 keeps 3 digits
    assert diff.max() > 0.0
