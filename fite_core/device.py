"""Where tensors live (CUDA when present, else the CPU) and in which precision the heavy
matmuls of inference run (float32, or bfloat16 where the hardware has it)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import torch

from fite_core.errors import FiteError

#: the names ``--precision`` takes
PRECISIONS: tuple[str, ...] = ("fp32", "bf16", "auto")
#: CPU flags (Linux ``/proc/cpuinfo``) of native bfloat16 matmuls: AMX tiles, AVX-512 BF16
BF16_CPU_FLAGS: tuple[str, ...] = ("amx_bf16", "avx512_bf16")


def default_device() -> torch.device:
    """CUDA when present, else CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``device`` as a :class:`torch.device`; None (or ``"auto"``) = :func:`default_device`."""
    if device is None or str(device) == "auto":
        return default_device()
    return torch.device(device)


def cpu_flags(path: str | Path = "/proc/cpuinfo") -> set[str]:
    """The CPU's feature flags (empty where ``path`` cannot be read: not Linux)."""
    try:
        text = Path(path).read_text(errors="replace")
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def bf16_native(device: torch.device) -> bool:
    """Whether ``device`` multiplies bfloat16 natively: a CUDA device with bf16, a CPU with
    AMX or AVX-512 BF16 (:data:`BF16_CPU_FLAGS`)."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    return bool(cpu_flags() & set(BF16_CPU_FLAGS))


def resolve_precision(precision: str | torch.dtype | None, device: torch.device
                      ) -> torch.dtype:
    """``"fp32"`` -> float32, ``"bf16"`` -> bfloat16, ``"auto"`` -> bfloat16 where
    :func:`bf16_native` else float32; None = ``"fp32"``; a dtype passes through."""
    if isinstance(precision, torch.dtype):
        return precision
    name = "fp32" if precision is None else str(precision)
    if name not in PRECISIONS:
        raise FiteError("unknown precision", field="precision",
                        expected="|".join(PRECISIONS), found=name)
    if name == "auto":
        return torch.bfloat16 if bf16_native(device) else torch.float32
    return torch.bfloat16 if name == "bf16" else torch.float32


def precision_name(dtype: torch.dtype) -> str:
    """``"bf16"`` or ``"fp32"``."""
    return "bf16" if dtype == torch.bfloat16 else "fp32"


@contextlib.contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """torch's intra-op thread count set to ``threads`` (0: left as it is) inside the block
    and restored after it, so a command run in-process does not slow the next one."""
    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)
