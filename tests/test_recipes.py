"""minic3dm.recipes: every category's recipe builds a valid TrainConfig with its measured settings
(teacher D, weights, features, networks, fresh pools, lifting steps); your own data gets the
library defaults; bad recipes and unknown names are refused."""
from types import SimpleNamespace

import pytest
import torch

from data_synth import get_category, make_dataset
from minic3dm import recipes
from minic3dm.losses import LossWeights
from minic3dm.nrsfm import C3DPOConfig
from minic3dm.train import TrainConfig, default_model_config

TEACHER_D3 = SimpleNamespace(basis=torch.zeros(4, 10, 3))  # only the basis's (D+1, K, 3) shape is read


@pytest.fixture(scope="module")
def car_sample():
    return make_dataset("car", 1, seed=0, image_size=32, progress=False)[0]


@pytest.mark.parametrize("name", sorted(recipes.RECIPES))
def test_every_recipe_names_a_category_and_builds_a_valid_config(name, car_sample):
    recipe = recipes.get(name)
    category = get_category(name)
    assert recipe.n_basis == (3 if name == "car" else category.n_alpha)  # car: 3, else the category's modes
    config = recipe.train_config(car_sample, TEACHER_D3)
    assert isinstance(config, TrainConfig) and config.model.D == 3 and config.max_steps == recipe.steps
    assert (config.weights, config.features, config.fresh_pool, config.fresh_every) == \
        (recipe.weights, recipe.features, 200, 40)
    assert config.model == default_model_config(car_sample, 3, **recipe.model)
    assert recipe.fresh_source() is not None and recipe.predict_refine_steps == 100


def test_the_car_and_face_recipes_are_the_measured_settings(car_sample):
    car, face = recipes.get("car"), recipes.get("face")
    assert car.weights == LossWeights(w_percep=1.0, w_R=10.0, eps_R=0.05) and car.weights.w_mask == 0.0
    assert car.features == "photometric" and car.model == {"phi_context": True}
    config = car.train_config(car_sample, TEACHER_D3)
    assert config.model.phi_context and config.model.camera_model == "perspective" and config.model.image_size == 32
    assert face.weights == LossWeights(w_mask=1.0) and face.features == "filterbank" and face.model == {}


def test_own_data_gets_the_library_defaults_without_fresh_samples(car_sample):
    recipe = recipes.get(None)
    assert recipe is recipes.OWN_DATA and recipe.n_basis == C3DPOConfig().n_basis
    config = recipe.train_config(car_sample, TEACHER_D3, seed=3, max_minutes=1.0)
    defaults = TrainConfig()
    assert (config.weights, config.features, config.fresh_pool) == (defaults.weights, defaults.features, 0)
    assert config.model == default_model_config(car_sample, 3) and config.seed == 3 and config.max_minutes == 1.0
    assert recipe.fresh_source() is None


def test_fresh_samples_come_from_the_category_at_the_asked_size():
    source = recipes.get("face").fresh_source(image_size=16)
    batch = source(3, 5)
    assert len(batch) == 3 and batch[0]["image"].shape == (3, 16, 16) and batch[0]["camera"] == "orthographic"


def test_the_recipe_teacher_lifts_with_the_recipe_refinement_steps():
    data = make_dataset("face", 20, seed=1, image_size=32, progress=False)
    teacher = recipes.get("face").fit_teacher(data, seed=0, n_basis=2, config=C3DPOConfig(n_steps=5, n_refine_steps=3))
    assert teacher.basis.shape[0] == 3 and teacher.config.n_refine_steps == recipes.get("face").predict_refine_steps


def test_ablations_change_one_weight():
    recipe = recipes.get("car").with_weights(w_percep=0.0)
    assert recipe.weights.w_percep == 0.0 and recipe.weights.w_R == recipes.get("car").weights.w_R
    assert recipes.get("car").weights.w_percep == 1.0  # the recipe itself is unchanged


@pytest.mark.parametrize("changes, message", [
    (dict(n_basis=-1), "n_basis must be an int >= 0"),
    (dict(features="vgg"), "features must be one of"),
    (dict(model={"depth": 3}), "C3DMConfig does not have"),
    (dict(weights={"w_pr": 1.0}), "weights must be a LossWeights"),
    (dict(fresh_every=0), "fresh_every must be an int >= 1"),
    (dict(name=None), "fresh_pool needs a synthetic category"),
])
def test_bad_recipes_are_refused(changes, message):
    with pytest.raises(ValueError, match=message):
        recipes.Recipe(**{**dict(name="car", n_basis=3), **changes})


def test_unknown_names_are_refused():
    with pytest.raises(ValueError, match="no recipe for category 'horse'"):
        recipes.get("horse")
