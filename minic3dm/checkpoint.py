"""Training checkpoints: everything needed to continue a run exactly where it stopped.

A checkpoint holds the model (config + weights), the optimiser state, the state of every
random generator the loop owns (batch sampler, sphere samples), the step counter and the
loss history. Resuming from it gives the same numbers as never having stopped.

Writes are atomic: the file goes to ``path + ".tmp"`` and is moved over ``path`` with
``os.replace``, so a run killed mid-write leaves the previous checkpoint intact.
"""
from __future__ import annotations

import os

import torch


def save_checkpoint(path: str | os.PathLike, state: dict) -> None:
    """Writes ``state`` (tensors, dicts, lists, numbers, strings) to ``path`` atomically."""
    path = os.fspath(path)
    tmp = f"{path}.tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device | None = "cpu") -> dict:
    """The state written by ``save_checkpoint`` (plain data only: ``weights_only``)."""
    return torch.load(os.fspath(path), map_location=map_location, weights_only=True)
