"""The ablations the benchmarks train, written once: a recipe with one loss term switched off (the
rows of the paper's Table 1, and the terms it does not ablate), or with the other appearance
features. ``bench_c3dm.py`` and ``reproduce_tables.py`` pick their rows from here."""
from __future__ import annotations

import dataclasses

from minic3dm import recipes

TERMS_OFF = {
    "no repro": {"w_repro": 0.0},
    "no basis": {"w_basis": 0.0},
    "no percep": {"w_percep": 0.0},
    "no emb-align": {"w_emb_align": 0.0},
    "no mask": {"w_mask": 0.0},
    "no tex": {"w_tex_photo": 0.0, "w_tex_percep": 0.0},
}
"""An ablation's name -> the ``LossWeights`` it sets to zero."""
FEATURES = {"photometric features": "photometric", "filter-bank features": "filterbank"}
"""An ablation's name -> the ``Recipe.features`` it trains with."""


def ablated(recipe: recipes.Recipe, name: str) -> recipes.Recipe:
    """``recipe`` with the ablation ``name`` applied (``"full"``: unchanged)."""
    if name == "full":
        return recipe
    if name in FEATURES:
        return dataclasses.replace(recipe, features=FEATURES[name])
    return recipe.with_weights(**TERMS_OFF[name])
