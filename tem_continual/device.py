"""Which torch device a run uses: ``auto`` (CUDA when there is one), ``cpu`` or ``cuda``.

The code path is the same on every device: models move once, data moves once per batch, and
results come back to the CPU once per call. On the CPU, runs stay deterministic for a seed.
"""

from __future__ import annotations

import torch

from tem_continual.errors import TemContinualError

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(name: str | torch.device | None) -> torch.device:
    """The torch device for ``name``; asking for CUDA where there is none is an error."""
    if isinstance(name, torch.device):
        if name.type == "cuda":
            resolve_device("cuda")  # the same check as for the name
        return name
    name = name or "auto"
    if name not in DEVICES:
        raise TemContinualError(f"device: expected one of {list(DEVICES)}, got {name!r}")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise TemContinualError(
            "device: 'cuda' was asked for, but torch sees no CUDA device here "
            f"(torch {torch.__version__}); use --device cpu or auto"
        )
    return torch.device(name)


def model_device(model: torch.nn.Module) -> torch.device:
    """The device of a model's first parameter (CPU for a model without parameters)."""
    for p in model.parameters():
        return p.device
    return torch.device("cpu")


def matmul_gflops(n: int = 2048, repeats: int = 10) -> float:
    """float32 n x n matmul rate with this process's thread count: the yardstick every timing
    is given beside, since machines (and a shared machine from minute to minute) differ."""
    import time

    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    t = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * n**3 * repeats / (time.perf_counter() - t) / 1e9
