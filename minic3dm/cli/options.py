"""Option parsing shared by the demo and the commands (``minic3dm.demo``, ``minic3dm.cli``): the
argparse types and the checks that run before any work."""
from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

from minic3dm.losses.min_k import batch_problem
from minic3dm.nrsfm import C3DPOConfig


def positive(kind):
    """An argparse ``type``: ``kind`` (``int`` or ``float``) of the text, finite and > 0."""
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                             f"got {text!r}") from None
        if not (value > 0 and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"must be {'' if kind is int else 'a finite number '}> 0, got {text}")
        return value
    return parse


def output_problem(out: Path) -> str | None:
    """Why a command could not write into the folder ``out`` (None: it can), checked before any work."""
    if out.exists():
        if not out.is_dir():
            return f"{out} exists and is not a folder"
        return None if os.access(out, os.W_OK | os.X_OK) else f"{out}: the folder is not writable"
    parent = next(p for p in out.absolute().parents if p.exists())
    if not parent.is_dir():
        return f"{parent} is not a folder, so {out} cannot be created"
    return None if os.access(parent, os.W_OK | os.X_OK) else f"{out} cannot be created ({parent} is not writable)"


def min_k_batch_problem(batch_size: int, processes: int = 1) -> str | None:
    """``--batch-size``'s problem for the min-k perceptual loss (``losses.min_k.batch_problem``), or None."""
    problem = batch_problem(batch_size, processes)
    return None if problem is None else f"argument --batch-size: {problem}"


def teacher_config(steps: int | None) -> C3DPOConfig | None:
    """C3DPO's settings for ``--teacher-steps``: ``steps`` steps for the fit and for its
    refinement (None: the defaults)."""
    return None if steps is None else C3DPOConfig(n_steps=steps, n_refine_steps=steps)
