"""Training checkpoints: everything needed to continue a run exactly where it stopped.

A checkpoint holds the model (config + weights), the optimiser state, the state of every
random generator the loop owns (batch sampler, sphere samples), the step counter and the
loss history. Resuming from it gives the same numbers as never having stopped.

Writes are atomic (``minic3dm.io.replace_atomically``): a run killed mid-write leaves the
previous checkpoint intact.
"""
from __future__ import annotations

import os

import torch

from minic3dm.io import replace_atomically


def save_checkpoint(path: str | os.PathLike, state: dict) -> None:
    """Writes ``state`` (tensors, dicts, lists, numbers, strings) to ``path`` atomically."""
    replace_atomically(path, lambda tmp: torch.save(state, tmp))


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device | None = "cpu") -> dict:
    """The state written by ``save_checkpoint`` (plain data only: ``weights_only``)."""
    return torch.load(os.fspath(path), map_location=map_location, weights_only=True)
