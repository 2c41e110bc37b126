"""Tests of the command-line programs on tiny settings: ``python -m minic3dm.train`` writes a run
folder and continues it exactly (after Ctrl-C too), ``python -m minic3dm.evaluate`` scores it,
``python -m minic3dm.reconstruct`` writes depth, canonical maps and point clouds of new images;
bad options and files stop with argparse errors (exit status 2) that name the problem."""
import dataclasses
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from data_synth import make_dataset
from minic3dm.checkpoint import load_checkpoint
from minic3dm.cli import evaluate as evaluate_cli
from minic3dm.cli import reconstruct as reconstruct_cli
from minic3dm.cli import runs
from minic3dm.cli import train as train_cli
from minic3dm.io import save_png
from minic3dm.nrsfm import C3DPOConfig
from minic3dm import recipes
from minic3dm.evaluate import protocol
from minic3dm.teacher import fit_teacher, lift
from minic3dm.userdata import save_user_dataset

TINY = ["--category", "car", "--n-train", "16", "--image-size", "32", "--teacher-steps", "10", "--batch-size", "4",
        "--fresh-pool", "0", "--checkpoint-every", "4", "--no-progress"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1",
       "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")])}


def train(out: Path, *options: str) -> int:
    return train_cli.main(TINY + ["--out", str(out), *options])


def new_run(base: Path, out: Path) -> Path:
    """A run folder holding only ``base``'s teacher (a later command loads it instead of fitting)."""
    out.mkdir()
    shutil.copy(base / runs.TEACHER, out / runs.TEACHER)
    return out


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A 12-step run of the car recipe (batch 4) on 16 rendered images, teacher fitted."""
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("cli") / "run"
    assert train(out, "--steps", "12") == 0
    return out


def history_rows(out: Path) -> list[list[str]]:
    return [line.split(",") for line in (out / runs.HISTORY).read_text().splitlines()]


@pytest.mark.slow
def test_train_writes_the_run_folder(run):
    assert sorted(p.name for p in run.iterdir()) == sorted([runs.RUN_JSON, runs.TEACHER, runs.CHECKPOINT,
                                                            runs.HISTORY])
    recorded = json.loads((run / runs.RUN_JSON).read_text())
    assert recorded["settings"]["recipe"] == "car" and recorded["settings"]["fresh_pool"] == 0
    assert recorded["limits"] == {"steps": 12, "minutes": None}
    state = load_checkpoint(run / runs.CHECKPOINT)
    assert state["step"] == 12 and state["run"]["train"]["weights"] == vars(recipes.get("car").weights)
    rows = history_rows(run)
    assert rows[0] == ["step", "pr", "repro", "percep", "emb_align", "tex", "total"]
    assert len(rows) == 13 and [int(r[0]) for r in rows[1:]] == list(range(1, 13))
    assert [float(r[-1]) for r in rows[1:]] == [h["total"] for h in state["history"]]  # exact: repr round-trips


@pytest.mark.slow
def test_teacher_file_round_trip(tmp_path):
    data = make_dataset("sphere", 16, seed=5, image_size=32)
    teacher = fit_teacher(data, 1, 0, C3DPOConfig(hidden=16, n_layers=1, n_steps=20, batch_size=16, n_refine_steps=10))
    runs.save_teacher(tmp_path / "teacher.pt", teacher)
    loaded = runs.load_teacher(tmp_path / "teacher.pt")
    for name in ("basis", "alpha", "R", "t", "keypoints_3d"):
        assert torch.equal(getattr(loaded, name), getattr(teacher, name).detach()), name
    assert loaded.config == teacher.config and loaded.camera == teacher.camera and loaded.scale == teacher.scale
    new = make_dataset("sphere", 4, seed=6, image_size=32)
    assert torch.equal(lift(loaded, new).R, lift(teacher, new).R)  # predict runs the same networks


@pytest.mark.slow
def test_ctrl_c_leaves_a_checkpoint_and_the_same_command_continues_exactly(run, tmp_path):
    """SIGINT to ``python -m minic3dm.train`` once it has checkpointed; exit status 130; the same
    command then ends where an uninterrupted run ends, weight for weight."""
    interrupted = new_run(run, tmp_path / "interrupted")
    command = [sys.executable, "-m", "minic3dm.train", *TINY, "--steps", "40", "--out", str(interrupted)]
    process = subprocess.Popen(command, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 300
        while not (interrupted / runs.CHECKPOINT).exists():
            assert process.poll() is None, process.stdout.read()[-3000:]
            assert time.monotonic() < deadline, "no checkpoint within 300 s"
            time.sleep(0.01)
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == train_cli.STOPPED, output[-3000:]
    stopped = load_checkpoint(interrupted / runs.CHECKPOINT)
    assert 4 <= stopped["step"] < 40 and f"stopped at step {stopped['step']}" in output
    assert len(history_rows(interrupted)) == stopped["step"] + 1

    assert train(interrupted, "--steps", "40") == 0
    straight = new_run(run, tmp_path / "straight")
    assert train(straight, "--steps", "40") == 0
    a, b = load_checkpoint(interrupted / runs.CHECKPOINT), load_checkpoint(straight / runs.CHECKPOINT)
    assert a["step"] == 40 and a["history"] == b["history"]
    for name, value in a["model"]["state_dict"].items():
        assert torch.equal(value, b["model"]["state_dict"][name]), name
    assert history_rows(interrupted) == history_rows(straight)


@pytest.mark.slow
def test_resume_continues_a_run_with_its_recorded_settings(run, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    before = load_checkpoint(copy / runs.CHECKPOINT)["history"]
    assert train_cli.main(["--out", str(copy), "--resume", "--steps", "14", "--no-progress"]) == 0
    assert "resuming from step 12" in capsys.readouterr().out
    state = load_checkpoint(copy / runs.CHECKPOINT)
    assert state["step"] == 14 and state["history"][:12] == before
    assert json.loads((copy / runs.RUN_JSON).read_text())["limits"]["steps"] == 14


@pytest.mark.slow
@pytest.mark.parametrize("options, message", [
    (["--seed", "1", "--steps", "12"], "holds a run with other settings (seed: 0 in the run, 1 now)"),
    (["--resume", "--n-train", "20"], "argument --resume: the options contradict the run in"),
])
def test_other_settings_for_a_run_are_refused(run, options, message, capsys):
    argv = (["--out", str(run)] + options) if "--resume" in options else TINY + ["--out", str(run)] + options
    with pytest.raises(SystemExit) as exit_info:
        train_cli.main(argv)
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.slow
def test_a_teacher_fitted_on_other_data_is_refused(run, tmp_path, capsys):
    other = new_run(run, tmp_path / "other")
    with pytest.raises(SystemExit) as exit_info:
        train_cli.main(TINY + ["--n-train", "20", "--steps", "2", "--out", str(other)])
    assert exit_info.value.code == 2
    assert "teacher.pt was fitted on 16 images of 14 keypoints, the run trains on 20 of 14" in capsys.readouterr().err
    assert not (other / runs.CHECKPOINT).exists()


@pytest.mark.parametrize("options, message", [
    (["--category", "car", "--steps", "2", "--minutes", "1"], "argument --minutes: not allowed with argument --steps"),
    (["--steps", "2"], "one of the arguments --category --data --mesh is required"),
    (["--category", "car"], "one of the arguments --steps --minutes is required"),
    (["--resume"], "argument --resume: {out} holds no run to continue"),
    (["--category", "car", "--steps", "2", "--image-size", "40"], "argument --image-size: must be a multiple of 16"),
    (["--category", "car", "--steps", "2", "--seed", "-1"], "argument --seed: must be >= 0"),
    (["--category", "car", "--steps", "2", "--fresh-pool", "3"], "argument --fresh-pool: must hold at least a batch"),
    (["--data", "/nonexistent/folder", "--steps", "2"], "argument --data: /nonexistent/folder: no such dataset folder"),
    (["--category", "car", "--steps", "2", "--n-train", "4", "--fresh-pool", "0"],
     "argument --batch-size: 10 is more than the 4 training images"),
    (["--category", "car", "--steps", "2", "--device", "toaster"], "argument --device must be a device name"),
    pytest.param(["--category", "car", "--steps", "2", "--device", "cuda"],
                 "argument --device is 'cuda', but CUDA is not available on this machine",
                 marks=pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")),
])
def test_bad_train_options_give_argparse_errors(options, message, tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_info:
        train_cli.main(options + ["--out", str(out), "--teacher-steps", "1", "--no-progress"])
    assert exit_info.value.code == 2
    assert message.format(out=out) in capsys.readouterr().err
    assert not (out / runs.TEACHER).exists()  # refused before any work


@pytest.mark.slow
def test_evaluate_prints_the_table_and_writes_json(run):
    result = subprocess.run([sys.executable, "-m", "minic3dm.evaluate", str(run), "--n-test", "2"], env=ENV,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "| C3DM |" in result.stdout and f"| oracle: {protocol.TEMPLATE_TRUE} |" in result.stdout
    report = json.loads((run / runs.EVALUATION).read_text())
    assert report["step"] == 12 and report["images"] == 2
    rows = {r["method"]: r for r in report["rows"]}
    assert all(math.isfinite(rows["C3DM"][k]) for k in ("d_depth", "kappa err", "d_pcl"))
    assert 0 <= rows["C3DM"]["kappa err"] <= 180


@pytest.mark.slow
def test_evaluate_on_a_folder_without_ground_truth(run, tmp_path, capsys):
    save_user_dataset(make_dataset("car", 3, seed=60, image_size=32), tmp_path / "cars", ground_truth=False)
    assert evaluate_cli.main([str(run), "--data", str(tmp_path / "cars"), "--json", str(tmp_path / "e.json")]) == 0
    assert "no ground truth" in capsys.readouterr().out
    report = json.loads((tmp_path / "e.json").read_text())
    rows = {r["method"]: r for r in report["rows"]}
    assert report["images"] == 3 and "d_depth" not in rows["C3DM"] and "kappa err" not in rows["C3DM"]
    assert not any(r["knows"] == "oracle" for r in report["rows"])  # no category, no template


@pytest.mark.slow
@pytest.mark.parametrize("case, message", [
    ("not a run", "not a run folder (no run.json"),
    ("no checkpoint", "the run has no checkpoint.pt yet"),
    ("missing data", "/nonexistent/folder: no such dataset folder"),
    ("other size", "holds perspective images of 16 x 16, the run's model takes perspective images of 32 x 32"),
])
def test_evaluate_refuses_what_it_cannot_score(case, message, run, tmp_path, capsys):
    folder, options = run, []
    if case in ("not a run", "no checkpoint"):
        folder = tmp_path / "run"
        folder.mkdir()
        if case == "no checkpoint":
            shutil.copy(run / runs.RUN_JSON, folder / runs.RUN_JSON)
    if case == "missing data":
        options = ["--data", "/nonexistent/folder"]
    if case == "other size":
        save_user_dataset(make_dataset("car", 3, seed=61, image_size=16), tmp_path / "small", ground_truth=False)
        options = ["--data", str(tmp_path / "small")]
    with pytest.raises(SystemExit) as exit_info:
        evaluate_cli.main([str(folder), "--n-test", "2", *options])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def image_folders(folder: Path, n: int, size: int = 32) -> tuple[Path, Path, list]:
    """``folder/images`` and ``folder/masks`` of ``n`` rendered car images (names ``car_<i>``)."""
    data = make_dataset("car", n, seed=70, image_size=size)
    for sub in ("images", "masks"):
        (folder / sub).mkdir(parents=True)
    for i in range(n):
        save_png(folder / "images" / f"car_{i}.png", data[i]["image"].permute(1, 2, 0).numpy())
        save_png(folder / "masks" / f"car_{i}.png", data[i]["mask"][0].numpy().astype(np.uint8) * 255)
    return folder / "images", folder / "masks", [data[i] for i in range(n)]


@pytest.mark.slow
def test_reconstruct_writes_depth_canonical_maps_and_point_clouds(run, tmp_path):
    images, masks, samples = image_folders(tmp_path, 3)
    out = tmp_path / "out"
    result = subprocess.run([sys.executable, "-m", "minic3dm.reconstruct", str(run), str(images), "--masks", str(masks),
                             "--out", str(out)], env=ENV, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    names = [f"car_{i}" for i in range(3)]
    for sub, suffix in (("depth", "png"), ("canonical", "png"), ("ply", "ply")):
        assert sorted(p.name for p in (out / sub).iterdir()) == [f"{n}.{suffix}" for n in names]
    saved = np.load(out / "reconstruction.npz")
    assert list(saved["names"]) == names and saved["depth"].shape == (3, 1, 32, 32)
    assert saved["kappa"].shape == (3, 3, 32, 32) and saved["R"].shape == (3, 3, 3)
    for i, name in enumerate(names):
        mask = samples[i]["mask"][0].numpy()
        depth = np.asarray(Image.open(out / "depth" / f"{name}.png"))
        assert depth.shape == (32, 32) and (depth[~mask] == 255).all() and depth[mask].min() == 0
        assert np.asarray(Image.open(out / "canonical" / f"{name}.png")).shape == (32, 32, 3)
        cloud = trimesh.load(out / "ply" / f"{name}.ply")
        assert len(cloud.vertices) == mask.sum() and np.isfinite(cloud.vertices).all()
        points = saved["points"][i].transpose(1, 2, 0)[mask]  # camera frame: the PLY holds the mask pixels' points
        assert np.allclose(cloud.vertices, points, atol=1e-5)
        assert (points[:, 2] > 0).all()  # in front of the perspective camera


@pytest.mark.slow
@pytest.mark.parametrize("case, message", [
    ("missing mask", "images without a mask in {masks}: ['car_1']"),
    ("stray mask", "masks without an image in {images}: ['extra']"),
    ("other size", "holds 16 x 16 images, the model of {run} takes 32 x 32"),
    ("empty mask", "car_0.png: no foreground pixel"),
    ("not a run", "not a run folder (no run.json"),
])
def test_reconstruct_refuses_mismatched_folders(case, message, run, tmp_path, capsys):
    images, masks, _ = image_folders(tmp_path, 2, size=16 if case == "other size" else 32)
    if case == "missing mask":
        (masks / "car_1.png").unlink()
    if case == "stray mask":
        shutil.copy(masks / "car_0.png", masks / "extra.png")
    if case == "empty mask":
        save_png(masks / "car_0.png", np.zeros((32, 32), np.uint8))
    run_folder = tmp_path if case == "not a run" else run
    with pytest.raises(SystemExit) as exit_info:
        reconstruct_cli.main([str(run_folder), str(images), "--masks", str(masks), "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert message.format(images=images, masks=masks, run=run) in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("category, options", [
    ("car", []),
    ("face", ["--seed", "3", "--batch-size", "6", "--n-train", "300", "--image-size", "32", "--n-basis", "4"]),
])
def test_the_command_and_the_demo_train_with_the_same_recipe_and_config(category, options, tmp_path):
    """One source for a category's training: at the same options ``python -m minic3dm.train`` and
    ``python -m minic3dm.demo`` build the same ``Recipe`` (hence teacher D, fresh pools and their
    renderer) and the same ``TrainConfig``, but for the command's checkpointing."""
    from minic3dm import demo

    common = ["--category", category, "--steps", "700", *options]
    cli_args = train_cli.parse_args(common + ["--out", str(tmp_path / "run")])
    demo_args = demo.parse_args(common + ["--out", str(tmp_path / "demo")])
    recipe = runs.run_recipe(cli_args.settings)
    demo_recipe = recipes.get(category)
    assert recipe == dataclasses.replace(demo_recipe, n_basis=demo_args.n_basis or demo_recipe.n_basis,
                                         n_train=demo_args.n_train, image_size=demo_args.image_size)
    if not options:
        assert recipe == demo_recipe  # the defaults of a run are the category's recipe
    sample = make_dataset(category, 1, seed=0, image_size=demo_args.image_size, progress=False)[0]
    teacher = SimpleNamespace(basis=torch.zeros(recipe.n_basis + 1, sample["keypoints"].shape[0], 3))
    train = [sample] * demo_args.n_train
    cli_config = train_cli.train_config(cli_args, recipe, sample, teacher, cli_args.device)
    demo_config = demo.train_config(demo_args, demo_recipe, train, teacher)
    assert cli_config.checkpoint_path == str(tmp_path / "run" / runs.CHECKPOINT)
    assert dataclasses.replace(cli_config, checkpoint_path=None, checkpoint_every=demo_config.checkpoint_every) \
        == demo_config


@pytest.mark.slow
def test_a_mesh_file_trains_and_evaluates_with_the_mesh_recipe(tmp_path, capsys):
    """Your own object: a multi-part open mesh file goes through train --mesh and evaluate."""
    torch.set_num_threads(1)
    parts = [trimesh.creation.box().apply_translation((-0.5, 0, 0)),
             trimesh.creation.box(extents=(1, 0.6, 0.6)).apply_translation((0.5, 0, 0))]
    parts[1].update_faces(parts[1].triangles_center[:, 0] < 0.9)  # an open end
    mesh = tmp_path / "parts.obj"
    trimesh.util.concatenate(parts).export(mesh)
    out = tmp_path / "run"
    assert train_cli.main(["--mesh", str(mesh), "--out", str(out), "--steps", "4", "--n-train", "24",
                           "--image-size", "32", "--teacher-steps", "10", "--batch-size", "8", "--fresh-pool", "8",
                           "--fresh-every", "2", "--no-progress"]) == 0
    settings = json.loads((out / runs.RUN_JSON).read_text())["settings"]
    assert settings["recipe"] == "mesh" and settings["mesh"] == str(mesh.resolve()) and settings["category"] is None
    assert runs.load_teacher(out / runs.TEACHER).basis.shape[0] == 1  # rigid: D = 0
    assert evaluate_cli.main([str(out), "--n-test", "4"]) == 0
    rows = {r["method"]: r for r in json.loads((out / runs.EVALUATION).read_text())["rows"]}
    assert math.isfinite(rows["C3DM"]["d_depth"])
    with pytest.raises(SystemExit):
        train_cli.main(["--mesh", str(tmp_path / "none.obj"), "--out", str(tmp_path / "bad"), "--steps", "1"])
    assert "argument --mesh" in capsys.readouterr().err
