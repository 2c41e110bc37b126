"""A run folder: what ``python -m minic3dm.train --out RUN`` writes and the other commands read.

    RUN/run.json         the run's settings (``SETTINGS``: data, recipe, seed, sizes) and the
                         limits of the last training command
    RUN/teacher.pt       the fitted C3DPO teacher (``save_teacher``)
    RUN/checkpoint.pt    the training checkpoint (``minic3dm.checkpoint``: model, optimiser,
                         random states, step, loss history)
    RUN/history.csv      one row per training step: the weighted loss terms and their total
    RUN/evaluation.json  the table of ``python -m minic3dm.evaluate RUN``

Every file is written atomically (``minic3dm.io``), so a run killed at any moment leaves
readable files. A run's data are rebuilt from its settings, as the demo builds them: a
synthetic category (built-in, or a ``--mesh`` file through ``Category.from_mesh``) renders ``n_train``
training images with seed ``protocol.PROTOCOL.train_seed + seed`` and its held-out images with
``protocol.PROTOCOL.test_seed``; a ``--data`` folder trains on its instances
but a held-out ``protocol.PROTOCOL.test_fraction`` of them (split seeded by ``seed``).
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
from pathlib import Path

import torch

from minic3dm import recipes
from minic3dm.evaluate import protocol
from minic3dm.checkpoint import CheckpointError, load_checkpoint, read_torch_file
from minic3dm.io import replace_atomically, write_text
from minic3dm.losses import TERMS
from minic3dm.model import C3DM
from minic3dm.nrsfm import C3DPOConfig, C3DPOResult
from minic3dm.nrsfm.c3dpo_net import C3DPOModel
from minic3dm.userdata import UserDataError, load_user_dataset

RUN_JSON, TEACHER, CHECKPOINT, HISTORY, EVALUATION = (
    "run.json", "teacher.pt", "checkpoint.pt", "history.csv", "evaluation.json")
SETTINGS = ("category", "data", "mesh", "recipe", "seed", "batch_size", "n_train", "image_size", "n_basis", "teacher_steps",
            "fresh_pool", "fresh_every")
"""What defines a run: a command that continues it must have the same values."""


class RunError(ValueError):
    """A folder is not a run folder, or lacks the file a command needs."""


# ----------------------------------------------------------------------------- settings


def read_run(folder: Path) -> dict | None:
    """``{"settings": {...}, "limits": {...}}`` of ``folder/run.json``; None if there is none.

    Raises:
        RunError: the file is not such a JSON object.
    """
    path = Path(folder) / RUN_JSON
    if not path.exists():
        return None
    try:
        run = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise RunError(f"{path}: not a readable run file ({error})") from None
    if isinstance(run, dict) and isinstance(run.get("settings"), dict):
        run["settings"].setdefault("mesh", None)  # run files from before --mesh
    if not (isinstance(run, dict) and isinstance(run.get("settings"), dict) and set(run["settings"]) == set(SETTINGS)):
        raise RunError(f"{path}: not a run file of minic3dm.train (expected the settings {list(SETTINGS)})")
    return run


def write_run(folder: Path, settings: dict, limits: dict) -> None:
    """Writes ``folder/run.json``."""
    write_text(Path(folder) / RUN_JSON, json.dumps({"settings": settings, "limits": limits}, indent=2) + "\n")


def setting_differences(recorded: dict, current: dict) -> list[str]:
    """``["seed: 0 in the run, 1 now", ...]`` for the settings that differ."""
    return [f"{key}: {recorded[key]!r} in the run, {current[key]!r} now" for key in SETTINGS
            if recorded[key] != current[key]]


def data_recipe(category: str | None, mesh: str | None = None) -> recipes.Recipe:
    """The recipe of a run's data, which gives a new run's teacher D, training-set size, image size
    and fresh pools: a synthetic category's own (``minic3dm.recipes``); ``recipes.MESH`` for a
    mesh file; for a category without one, the library defaults (``recipes.OWN_DATA``) with the
    ``Recipe`` defaults' fresh pools and image size; ``OWN_DATA`` for a folder (None)."""
    if mesh is not None:
        return recipes.MESH
    if category is None:
        return recipes.OWN_DATA
    return recipes.RECIPES.get(category) or dataclasses.replace(
        recipes.OWN_DATA, name=category, fresh_pool=recipes.Recipe.fresh_pool, image_size=recipes.Recipe.image_size)


def run_recipe(settings: dict) -> recipes.Recipe:
    """The ``Recipe`` a run trains with: the loss weights, features, networks and lifting steps
    of ``settings["recipe"]`` (``"default"``: ``recipes.OWN_DATA``; ``"mesh"``: ``recipes.MESH``),
    with the run's data settings: the category its fresh pools are rendered from, the teacher's
    D (``n_basis``, or the data's recipe's), the fresh pools, the image size and the training-set
    size. With the default settings of a category that has a recipe it is that recipe."""
    chosen = recipes.MESH if settings["recipe"] == recipes.MESH.name else \
        recipes.RECIPES.get(settings["recipe"], recipes.OWN_DATA)
    data = data_recipe(settings["category"], settings["mesh"])
    D = data.n_basis if settings["n_basis"] is None else settings["n_basis"]
    rendered = settings["category"] is not None or settings["mesh"] is not None
    return dataclasses.replace(chosen, name=settings["category"] or (data.name if rendered else None), n_basis=D,
                               fresh_pool=settings["fresh_pool"], fresh_every=settings["fresh_every"],
                               n_train=settings["n_train"], image_size=settings["image_size"] if rendered else None)


def run_category(settings: dict):
    """The ``data_synth`` Category a run renders: its built-in ``category``, or its ``mesh`` file
    through ``Category.from_mesh`` (default keypoints and camera); None for a folder.

    Raises:
        MeshError: the mesh file does not load or cannot make a category (``data_synth.meshes``).
    """
    from data_synth import Category, get_category
    from data_synth.meshes import load_mesh

    if settings["mesh"] is not None:
        return Category.from_mesh(load_mesh(settings["mesh"]), name=Path(settings["mesh"]).stem)
    return None if settings["category"] is None else get_category(settings["category"])


def require_run(folder: Path) -> dict:
    """The run of ``folder`` (``read_run``), which must have a checkpoint.

    Raises:
        RunError: naming ``folder``, if it holds no run or no checkpoint yet.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise RunError(f"{folder}: no such run folder")
    run = read_run(folder)
    if run is None:
        raise RunError(f"{folder}: not a run folder (no {RUN_JSON}; python -m minic3dm.train --out {folder} makes one)")
    if not (folder / CHECKPOINT).exists():
        raise RunError(f"{folder}: the run has no {CHECKPOINT} yet (it stopped before its first checkpoint)")
    return run


# ----------------------------------------------------------------------------- data


def _folder_split(settings: dict):
    """(train, held-out) ``UserDataset`` of a ``--data`` run."""
    dataset = load_user_dataset(settings["data"])
    if len({int(s["instance_id"]) for s in dataset}) < 3:
        raise UserDataError(f"{settings['data']}: needs at least 3 instances (some are held out, and the min-k "
                            f"perceptual loss compares two)")
    return dataset.split(protocol.PROTOCOL.test_fraction, seed=settings["seed"])


def training_data(settings: dict, progress: bool = True) -> tuple[list[dict], object]:
    """(the run's training samples, its ``data_synth`` Category or None for a folder).

    Raises:
        UserDataError: the run's ``--data`` folder does not load (``minic3dm.userdata``).
    """
    if settings["data"] is not None:
        return _folder_split(settings)[0].samples, None
    from data_synth import make_dataset

    category = run_category(settings)
    train = make_dataset(category, settings["n_train"], seed=protocol.PROTOCOL.train_seed + settings["seed"],
                         image_size=settings["image_size"], progress=progress)
    return [train[i] for i in range(len(train))], category


def held_out_data(settings: dict, n_test: int) -> list[dict]:
    """The run's held-out samples: ``n_test`` rendered ones, or the folder's held-out instances."""
    if settings["data"] is not None:
        return _folder_split(settings)[1].samples
    from data_synth import make_dataset

    test = make_dataset(run_category(settings), n_test, seed=protocol.PROTOCOL.test_seed,
                        image_size=settings["image_size"], progress=True)
    return [test[i] for i in range(len(test))]


# ----------------------------------------------------------------------------- files


def save_teacher(path: str | os.PathLike, teacher: C3DPOResult) -> None:
    """Writes a ``fit_c3dpo`` result atomically: its tensors and numbers, its config, and the
    weights of its networks (which ``predict`` runs)."""
    fields = {f.name: getattr(teacher, f.name) for f in dataclasses.fields(teacher) if f.name not in ("model", "config")}
    fields = {k: v.detach().cpu() if isinstance(v, torch.Tensor) else v for k, v in fields.items()}
    blob = {"fields": fields, "config": dataclasses.asdict(teacher.config), "networks": teacher.model.state_dict()}
    replace_atomically(path, lambda tmp: torch.save(blob, tmp))


def load_teacher(path: str | os.PathLike) -> C3DPOResult:
    """The teacher written by ``save_teacher``.

    Raises:
        CheckpointError: naming ``path``, if it is not such a file.
    """
    state = read_torch_file(path, ("fields", "config", "networks"), "teacher file (minic3dm.cli.runs.save_teacher)")
    try:
        config = C3DPOConfig(**state["config"])
        fields = state["fields"]
        K, D = fields["basis"].shape[1], fields["basis"].shape[0] - 1
        networks = C3DPOModel(K, D, config.n_hypotheses, config.hidden, config.n_layers,
                              unit_mean=fields["camera"] == "perspective", generator=torch.Generator())
        networks.load_state_dict(state["networks"])
        return C3DPOResult(**fields, model=networks, config=config)
    except (TypeError, ValueError, KeyError, RuntimeError, AttributeError, IndexError) as error:
        raise CheckpointError(f"{os.fspath(path)}: not a teacher of this version of minic3dm "
                              f"({type(error).__name__}: {error})") from None


def load_model(folder: Path, device: str | torch.device = "cpu") -> tuple[C3DM, int]:
    """(the C3DM of ``folder/checkpoint.pt`` on ``device`` in eval mode, its training step)."""
    path = Path(folder) / CHECKPOINT
    state = load_checkpoint(path)
    try:
        model = C3DM.from_blob(state["model"])
    except (TypeError, ValueError, RuntimeError) as error:
        raise CheckpointError(f"{path}: its config and weights do not make a C3DM ({error})") from None
    model.history = state["history"]
    return model.to(device).eval(), state["step"]


def write_history(path: str | os.PathLike, history: list[dict]) -> None:
    """Writes ``model.history`` as CSV: ``step`` (from 1), the terms of ``losses.TERMS`` that
    were trained, ``total``; the values exactly as logged (``repr`` of the floats)."""
    columns = [t for t in TERMS if any(t in row for row in history)] + ["total"]
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(["step"] + columns)
    for step, row in enumerate(history, start=1):
        writer.writerow([step] + [repr(row[c]) if c in row else "" for c in columns])
    write_text(path, text.getvalue())
