"""Tests of ``python -m minic3dm.demo``: a reduced run end to end trains with the category's recipe
(fresh samples included) and writes every promised file (PNG images that load, PLY clouds trimesh
parses with the right vertex counts, the table with the user-available baselines above the oracles),
on rendered data and on a dataset folder (``recipes.OWN_DATA``); bad options stop with a clear
argparse error."""
import dataclasses
import json
import math

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from minic3dm import demo, recipes
from minic3dm.evaluate import protocol
from minic3dm.userdata import load_user_dataset, save_user_dataset

SMALL = ["--n-train", "16", "--n-test", "2", "--image-size", "32", "--steps", "2", "--teacher-steps", "10"]
FIGURES = ("inputs.png", "canonical_maps.png", "reconstruction.png")


def check_outputs(out, test, promised, transfer):
    n = min(demo.SHOW, len(test))
    figures = FIGURES + (("texture_transfer.png",) if transfer else ())
    expected = {out / f for f in figures} | {out / "results.md", out / "metrics.json"}
    expected |= {out / "ply" / f"{kind}_{i}.ply" for kind in ("reconstruction", "full_shape") for i in range(n)}
    assert set(promised) == expected
    for f in figures:
        with Image.open(out / f) as image:
            assert image.format == "PNG" and min(image.size) > 50
            assert np.asarray(image.convert("L")).std() > 5  # not a blank canvas
    for i in range(n):
        recon = trimesh.load(out / "ply" / f"reconstruction_{i}.ply")
        assert isinstance(recon, trimesh.PointCloud)
        assert len(recon.vertices) == int(test[i]["mask"].sum())  # one point per mask pixel
        assert np.isfinite(recon.vertices).all() and recon.colors.shape == (len(recon.vertices), 4)
        full = trimesh.load(out / "ply" / f"full_shape_{i}.ply")
        assert len(full.vertices) == demo.FULL_SHAPE_POINTS and np.isfinite(full.vertices).all()
    assert not list(out.rglob("*.tmp"))
    return json.loads((out / "metrics.json").read_text())


def trained_runs(monkeypatch) -> list:
    """Records (teacher, TrainConfig, fresh_source) of each ``fit_c3dm`` call the demo makes."""
    runs, train = [], demo.fit_c3dm

    def record(data, teacher, config, fresh_source=None):
        runs.append((teacher, config, fresh_source))
        return train(data, teacher, config, fresh_source=fresh_source)

    monkeypatch.setattr(demo, "fit_c3dm", record)
    return runs


def assert_trains_with(recipe, teacher, config, fresh_source, steps):
    """The demo's run is the recipe's: its D, weights, features, networks, fresh pools, lifting."""
    assert teacher.basis.shape[0] == recipe.n_basis + 1
    assert teacher.config.n_refine_steps == recipe.predict_refine_steps
    assert (config.weights, config.features, config.fresh_pool, config.fresh_every) == \
        (recipe.weights, recipe.features, recipe.fresh_pool, recipe.fresh_every)
    assert all(getattr(config.model, k) == v for k, v in recipe.model.items())
    assert (fresh_source is not None) == (recipe.fresh_pool > 0)
    assert config.max_steps == steps


@pytest.mark.slow
def test_demo_end_to_end_on_rendered_data_trains_the_recipe(tmp_path, capsys, monkeypatch):
    torch.set_num_threads(1)
    out = tmp_path / "out"
    runs = trained_runs(monkeypatch)
    result = demo.main(SMALL + ["--category", "face", "--out", str(out)])
    ((teacher, config, fresh_source),) = runs
    assert_trains_with(recipes.get("face"), teacher, config, fresh_source, steps=2)
    assert config.weights.w_mask == 1.0 and not config.model.phi_context  # the face recipe: mask loss on
    _, test = demo.synthetic_data("face", 16, 2, 32, seed=0)  # the same held-out images again
    metrics = json.loads((out / "metrics.json").read_text())
    rows = {r["method"]: r for r in metrics["rows"]}
    transfer = rows["C3DM"]["tex err"] < rows[protocol.MEAN_COLOUR]["tex err"]
    check_outputs(out, test, result["files"], transfer)
    assert set(rows) == {protocol.C3DM, protocol.HULL, protocol.ELLIPSOID, protocol.MEAN_COLOUR,
                         protocol.TEMPLATE_PRED, protocol.TEMPLATE_TRUE, protocol.GT_RESAMPLED}
    assert {r["knows"] for r in metrics["rows"] if r["method"].startswith("template")} == {"oracle"}
    assert metrics["steps"] == 2 and metrics["recipe"] == "face"
    for key in ("d_depth", "kappa err", "d_pcl", "tex err"):
        assert math.isfinite(rows["C3DM"][key])
    assert 0 <= rows["C3DM"]["kappa err"] <= 180
    printed = capsys.readouterr().out
    line = printed.index(protocol.ORACLE_LINE)  # user-available rows above the line, oracles below
    assert printed.index("| C3DM |") < printed.index(f"| {protocol.HULL} |") < line
    assert line < printed.index(f"| oracle: {protocol.TEMPLATE_TRUE} |") and "d_depth (flip)" in printed
    results = (out / "results.md").read_text()
    assert results.startswith("| method |") and "recipe face" in results
    assert ("texture_transfer.png shows" if transfer else "texture_transfer.png is left out") in results


@pytest.mark.slow
def test_the_car_demo_trains_the_car_recipe(monkeypatch, tmp_path):
    class Stop(Exception):
        pass

    runs = []
    monkeypatch.setattr(demo, "fit_c3dm", lambda data, teacher, config, fresh_source=None: runs.append(
        (teacher, config, fresh_source)) or (_ for _ in ()).throw(Stop()))
    with pytest.raises(Stop):
        demo.main(SMALL[:-4] + ["--teacher-steps", "10", "--out", str(tmp_path / "out")])  # no --steps: the budget
    ((teacher, config, fresh_source),) = runs
    assert_trains_with(recipes.get("car"), teacher, config, fresh_source, steps=recipes.get("car").demo_steps)
    assert config.max_minutes is None and config.features == "photometric" and config.model.phi_context


@pytest.mark.slow
def test_demo_on_a_dataset_folder(tmp_path, monkeypatch):
    torch.set_num_threads(1)
    runs = trained_runs(monkeypatch)
    from data_synth import make_dataset

    save_user_dataset(make_dataset("car", 14, seed=3, image_size=32, n_instances=7), tmp_path / "cars",
                      ground_truth=False)
    out = tmp_path / "out"
    result = demo.main(SMALL + ["--data", str(tmp_path / "cars"), "--out", str(out), "--n-basis", "3"])
    ((teacher, config, fresh_source),) = runs  # own data: recipes.OWN_DATA, the library defaults
    assert teacher.basis.shape[0] == 4 and fresh_source is None
    assert_trains_with(dataclasses.replace(recipes.OWN_DATA, n_basis=3), teacher, config, fresh_source, steps=2)
    assert config.features == "filterbank" and not config.model.phi_context
    _, test = load_user_dataset(tmp_path / "cars").split(0.2, seed=0)
    metrics = json.loads((out / "metrics.json").read_text())
    rows = {r["method"]: r for r in metrics["rows"]}
    check_outputs(out, test, result["files"], rows["C3DM"]["tex err"] < rows[protocol.MEAN_COLOUR]["tex err"])
    assert set(rows["C3DM"]) == {"method", "knows", "tex err"}  # no ground truth: the colour error only
    assert "no ground truth" in (out / "results.md").read_text()


@pytest.mark.parametrize("options, message", [
    (["--category", "horse"], "invalid choice: 'horse'"),
    (["--minutes", "0"], "argument --minutes: must be a finite number > 0"),
    (["--minutes", "-2"], "argument --minutes: must be a finite number > 0"),
    (["--minutes", "soon"], "argument --minutes: expected a number, got 'soon'"),
    (["--steps", "0"], "argument --steps: must be > 0"),
    (["--steps", "2.5"], "argument --steps: expected an integer"),
    (["--seed", "-1"], "argument --seed: must be >= 0"),
    (["--image-size", "40"], "argument --image-size: must be a multiple of 16"),
    (["--device", "toaster"], "argument --device must be a device name (cpu, cuda, cuda:N or mps), got 'toaster'"),
    (["--data", "/nonexistent/folder"], "argument --data: /nonexistent/folder: no such dataset folder"),
])
def test_bad_options_give_argparse_errors(options, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        demo.parse_args(options)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_on_a_cpu_machine_is_a_clear_error(capsys):
    with pytest.raises(SystemExit):
        demo.parse_args(["--device", "cuda"])
    assert "argument --device is 'cuda', but CUDA is not available on this machine" in capsys.readouterr().err
