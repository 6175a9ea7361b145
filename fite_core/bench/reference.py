"""The machine's reference rate: the dense matmul every benchmark reports beside its figures."""

from __future__ import annotations

import time

import torch

from fite_core.device import default_device


def matmul_gflops(n: int = 1024, reps: int = 5, device: torch.device | None = None,
                  dtype: torch.dtype = torch.float32,
                  shape: tuple[int, int, int] | None = None) -> float:
    """Dense matmul rate (GFLOP/s) on ``device`` (default: CUDA when present, else the CPU)
    in ``dtype``, measured now: ``[m, k] @ [k, n]`` for ``shape = (m, k, n)``, default an
    ``n x n`` square. Stage two's decoder is compared with ``(rows, 256, 256)``, the shape
    of its layers."""
    dev = device or default_device()
    m, k, nn = shape if shape is not None else (n, n, n)
    a = torch.randn(m, k, device=dev).to(dtype)
    b = torch.randn(k, nn, device=dev).to(dtype)
    a @ b
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    if dev.type == "cuda":
        torch.cuda.synchronize()
    return 2.0 * m * k * nn * reps / (time.perf_counter() - t) / 1e9
