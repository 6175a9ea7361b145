"""Stage two's networks: the inference fast path."""

import torch

from fite_core.avatar.config import profile_config
from fite_core.avatar.networks import make_nets


def test_inference_fast_path_matches_module_path():
    """Eval-mode inference folds batch norm into the matmuls and runs softplus in place; it
    must compute what the plain modules compute."""
    cfg = profile_config("tiny")
    torch.manual_seed(1)
    nets = make_nets(cfg)
    nets.train()
    x = torch.randn(64, nets.decoder.in_ch)
    z = torch.randn(64, 64)
    with torch.no_grad():  # give the batch norms non-trivial running statistics
        for _ in range(3):
            nets.decoder(x * 2 + 1)
            nets.correction(z * 3)
    nets.eval()
    with torch.enable_grad():
        slow = nets.decoder(x), nets.correction(z)
    with torch.inference_mode():
        fast = nets.decoder(x), nets.correction(z)
    for a, b in zip((*slow[0], slow[1]), (*fast[0], fast[1]), strict=True):
        assert torch.allclose(a, b, atol=1e-5), (a - b).abs().max()
