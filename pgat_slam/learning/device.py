"""The torch device a learning setting names, shared by training and evaluation."""

from __future__ import annotations

import torch


def resolve_device(spec: str, local_rank: int = 0) -> torch.device:
    """'auto' -> cuda:<local_rank> if CUDA is available, else cpu; anything else as torch.device(spec)."""
    if spec == "auto":
        return torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    return torch.device(spec)
