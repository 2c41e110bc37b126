"""Per-category C3DM training settings: the loss weights, features and networks measured best.

The paper tunes its loss weights per dataset (App. F: the mask loss for some categories,
``w_R`` and ``w_emb_align`` picked from {1, 10}); this module holds our equivalent for the
synthetic categories, so that the demo, the benchmarks and a learner's own runs train each
category the same way. The car and face entries were measured with ``benchmarks/bench_c3dm.py``'s
data and evaluation (``benchmarks/RESULTS.md``, section "C3DM: issue 4 targets"), with fresh
samples; bird follows App. F, untested. A category that is not listed gets the library defaults
(``LossWeights()``, the filter-bank features, ``C3DMConfig``'s networks).

- ``face`` (orthographic): App. F, with the mask loss on. The filter bank beat raw colours;
  ``w_percep`` 1 instead of 0.1 changed little (1200 steps, d_depth / template at the predicted
  R / kappa error: 0.278 / 0.310 / 9.3 deg against 0.281 / 0.303 / 9.6), so App. F's 0.1 stays.
- ``bird``: App. F, with the mask loss on (not tuned).
- ``car`` (perspective): ``w_percep`` 1 instead of App. F's 0.1, ``w_R`` and ``w_emb_align`` at
  the defaults' 1 (App. F's grid {1, 10}), the mask loss off. Car seed 0, 1500 steps (d_depth /
  template at the predicted R / kappa error / rotation error): App. F's ``w_R = w_emb_align =
  10``, ``w_percep`` 0.1: 0.474 / 0.391 / 21.5 / 15.7 deg; these weights: 0.361 / 0.296 / 19.0 /
  12.7. Then raw colours in the appearance losses and Phi given the image's context
  (``C3DMConfig.phi_context``), seeds 0 / 1 / 2, 1500 steps: d_depth 0.331 / 0.623 / 0.318
  against 0.371 / 0.633 / 0.361 without the two (sessions 9-10).
"""
from __future__ import annotations

from minic3dm.losses import LossWeights
from minic3dm.train import TrainConfig, default_model_config

CATEGORY_WEIGHTS = {"car": {"w_percep": 1.0},
                    "face": {"w_mask": 1.0},
                    "bird": {"w_mask": 1.0}}
"""``LossWeights`` fields that differ from the defaults, per category."""

CATEGORY_FEATURES = {"car": "photometric", "face": "filterbank", "bird": "filterbank"}
"""``TrainConfig.features`` per category."""

CATEGORY_MODEL = {"car": {"phi_context": True}, "face": {}, "bird": {}}
"""``C3DMConfig`` fields that differ from the defaults, per category."""


def category_weights(name: str | None) -> LossWeights:
    """The category's loss weights (``LossWeights()`` for an unlisted name or None)."""
    return LossWeights(**CATEGORY_WEIGHTS.get(name, {}))


def category_setup(name: str | None, sample: dict, teacher) -> dict:
    """The category's ``TrainConfig`` fields besides the weights: ``features`` and ``model``.

    Args:
        name: category name (an unlisted one, or None for your own data, gets the filter bank
            and the default networks: what ``TrainConfig`` trains with by default).
        sample: one sample of the training data; teacher: its ``fit_teacher`` result (gives D).

    Returns:
        ``{"features": str, "model": C3DMConfig}``, to pass on as ``TrainConfig(**setup, ...)``.
    """
    D = int(teacher.basis.shape[0]) - 1
    return {"features": CATEGORY_FEATURES.get(name, TrainConfig.features),
            "model": default_model_config(sample, D, **CATEGORY_MODEL.get(name, {}))}
