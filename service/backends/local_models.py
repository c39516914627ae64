"""Loading transformers checkpoints for the model backends: from local directories only, never from a hub."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import torch

T = TypeVar("T")
M = TypeVar("M", bound=torch.nn.Module)


class ModelLoadError(RuntimeError):
    """A checkpoint directory is missing or unreadable; the message names the setting that points at it."""


def load_local(from_pretrained: Callable[..., T], path: str, setting: str) -> T:
    """``from_pretrained(path, local_files_only=True)``, with failures reported as ``setting=path``."""
    # A path that is no directory would be taken for a hub repo id and looked up in the hub cache.
    if not Path(path).is_dir():
        raise ModelLoadError(f"{setting}={path!r} is not a directory")
    try:
        return from_pretrained(path, local_files_only=True)
    except Exception as error:  # anything transformers raises for a bad checkpoint: re-raised with the setting
        raise ModelLoadError(f"{setting}={path!r} could not be loaded: {error}") from error


def load_model(from_pretrained: Callable[..., M], path: str, setting: str, device: str) -> M:
    """A model ready for inference on ``device``: eval mode, float16 on CUDA (half the memory, tensor cores) and
    float32 elsewhere (float16 is slow or unsupported on CPUs)."""
    dtype = torch.float16 if torch.device(device).type == "cuda" else torch.float32
    return load_local(from_pretrained, path, setting).to(device=device, dtype=dtype).eval()
