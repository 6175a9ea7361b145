"""The machine's reference rate: the dense matmul every benchmark reports beside its figures."""

from __future__ import annotations

import time

import torch

from fite_core.device import default_device


def matmul_gflops(n: int = 1024, reps: int = 5, device: torch.device | None = None) -> float:
    """Dense float32 ``n x n`` matmul rate (GFLOP/s) on ``device`` (default: CUDA when present,
    else the CPU), measured now."""
    dev = device or default_device()
    a, b = torch.randn(n, n, device=dev), torch.randn(n, n, device=dev)
    a @ b
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    if dev.type == "cuda":
        torch.cuda.synchronize()
    return 2.0 * n ** 3 * reps / (time.perf_counter() - t) / 1e9
