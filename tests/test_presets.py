"""minic3dm.presets: each category's training settings build a valid TrainConfig; the car and face
ones are the measured settings; anything else gets the library defaults."""
from types import SimpleNamespace

import pytest
import torch

from data_synth import get_category, make_dataset
from minic3dm.losses import LossWeights
from minic3dm.presets import CATEGORY_FEATURES, CATEGORY_MODEL, CATEGORY_WEIGHTS, category_setup, category_weights
from minic3dm.train import TrainConfig, default_model_config

TEACHER_D3 = SimpleNamespace(basis=torch.zeros(4, 10, 3))  # only the basis's (D+1, K, 3) shape is read


@pytest.fixture(scope="module")
def car_sample():
    return make_dataset("car", 1, seed=0, image_size=32, progress=False)[0]


def test_the_three_tables_list_the_same_categories():
    assert set(CATEGORY_WEIGHTS) == set(CATEGORY_FEATURES) == set(CATEGORY_MODEL)


@pytest.mark.parametrize("name", sorted(CATEGORY_WEIGHTS))
def test_every_preset_names_a_category_and_builds_a_valid_config(name, car_sample):
    get_category(name)
    config = TrainConfig(weights=category_weights(name), **category_setup(name, car_sample, TEACHER_D3))
    assert config.model.D == 3


def test_the_car_preset_is_the_measured_setting(car_sample):
    weights = category_weights("car")
    assert weights.w_percep == 1.0 and weights.w_mask == 0.0
    setup = category_setup("car", car_sample, TEACHER_D3)
    assert setup["features"] == "photometric"
    assert setup["model"].phi_context and setup["model"].camera_model == "perspective"
    assert setup["model"].image_size == 32
    assert category_weights("face").w_mask == 1.0
    assert category_setup("face", car_sample, TEACHER_D3)["features"] == "filterbank"


@pytest.mark.parametrize("name", [None, "sphere"])
def test_unlisted_categories_get_the_library_defaults(name, car_sample):
    assert category_weights(name) == LossWeights()
    setup = category_setup(name, car_sample, TEACHER_D3)
    assert setup == {"features": TrainConfig().features, "model": default_model_config(car_sample, 3)}
