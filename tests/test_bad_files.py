"""Nothing lost, nothing cryptic (files): every damaged or foreign file a reader is given raises
the module's named error with the path; a resume that does not match its checkpoint is refused
naming what differs; a checkpoint folder that cannot be written fails before the first step;
and a writer killed mid-write (SIGKILL) leaves the previous file intact.

Each parametrised case is one bad input. Kill tests pause a real writer subprocess in the middle
of its write (the harness below wraps the lowest-level write call so that part of the new bytes
is on disk), then SIGKILL it.
"""
import dataclasses
import io
import os
import pickle
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import zipfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from data_synth import DatasetFileError, SyntheticDataset, get_category, make_dataset
from minic3dm import train as train_module
from minic3dm.checkpoint import CheckpointError, load_checkpoint
from minic3dm.losses import LossWeights
from minic3dm.model import C3DM
from minic3dm.train import TrainConfig, default_model_config, train_c3dm
from minic3dm.userdata import UserDataError, load_user_dataset, save_user_dataset

from conftest import ground_truth_teacher

REPO = Path(__file__).resolve().parents[1]
TINY = dict(widths=(8, 16, 16, 16), fused_channels=8, head_hidden=16, mlp_hidden=16, D_beta=4)


def tiny_config(data, D, **overrides):
    """Settings of a few-second run (tests/test_train.py's tiny model)."""
    model = default_model_config(data[0], D, **TINY)
    settings = dict(batch_size=4, max_steps=2, lr=1e-3, lr_schedule="constant", seed=0, model=model, progress=False,
                    weights=LossWeights(mask_samples=100, percep_pixels=None), checkpoint_every=1000)
    return TrainConfig(**{**settings, **overrides})


def tiny_run(name="car", n=12):
    """(data, teacher, D) of a tiny training run on ``n`` images of a category."""
    category = get_category(name)
    data = make_dataset(category, n, seed=3, image_size=32, n_instances=n // 2)
    return data, ground_truth_teacher(category, data), category.deformation_fields.shape[1]


@pytest.fixture(scope="module")
def car(tiny_car):
    """``tiny_run()``'s data, teacher and D, rendered once for the session (``tests/conftest.py``)."""
    return tiny_car


@pytest.fixture(scope="module")
def files(car, tmp_path_factory):
    """Good files of each kind, written by the project's own writers."""
    root = tmp_path_factory.mktemp("good")
    checkpoint = root / "run.pt"
    model = train_c3dm(car.data, car.teacher, tiny_config(car.data, car.D, checkpoint_path=str(checkpoint)))
    model.save(root / "model.pt")
    car.data.save(root / "data.npz")
    save_user_dataset(car.data.subset(range(4)), root / "folder")
    return SimpleNamespace(root=root, checkpoint=checkpoint, model=root / "model.pt", dataset=root / "data.npz",
                           folder=root / "folder")


# ----------------------------------------------------------------------------- damaged and foreign files


def damaged_member(good: bytes) -> bytes:
    """The zip ``good`` with a byte of its largest compressed member flipped (a CRC / zlib error)."""
    with zipfile.ZipFile(io.BytesIO(good)) as zf:
        info = max(zf.infolist(), key=lambda i: i.compress_size)
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    damaged = bytearray(good)
    damaged[start + info.compress_size // 2] ^= 0xFF
    return bytes(damaged)


def bad_bytes(kind: str, good: bytes) -> bytes | None:
    """A damaged or foreign file of ``kind`` (None: no file at all)."""
    buffer = io.BytesIO()
    if kind == "missing":
        return None
    if kind == "empty":
        return b""
    if kind == "truncated":
        return good[:len(good) // 2]
    if kind == "text":
        return b"keypoints: 1 2 3\nthis is not a binary file\n"
    if kind == "npy":
        np.save(buffer, np.ones((3, 2)))
    elif kind == "pickle":
        pickle.dump({"model": [1, 2, 3], "keypoints": "x"}, buffer, protocol=2)
    elif kind == "torch tensor":
        torch.save(torch.ones(3), buffer)
    elif kind == "torch dict of other keys":
        torch.save({"weights": torch.ones(3), "step": 1}, buffer)
    elif kind == "npz of other keys":
        np.savez(buffer, something=np.ones(3))
    elif kind == "damaged member":
        return damaged_member(good)
    else:
        raise AssertionError(kind)
    return buffer.getvalue()


def put(path: Path, data: bytes | None) -> Path:
    if path.exists():
        path.unlink()
    if data is not None:
        path.write_bytes(data)
    return path


def assert_names(error, path):
    assert str(path) in str(error.value), str(error.value)


CHECKPOINT_KINDS = ["empty", "truncated", "text", "npy", "pickle", "torch tensor", "torch dict of other keys",
                    "npz of other keys", "model file", "checkpoint file"]


def bad_checkpoint(kind, files, path):
    if kind in ("model file", "checkpoint file"):  # a good file of the other kind
        return put(path, (files.model if kind == "model file" else files.checkpoint).read_bytes())
    return put(path, bad_bytes(kind, files.checkpoint.read_bytes()))


@pytest.mark.parametrize("reader, kind", [(reader, kind) for reader, own in (("load_checkpoint", "checkpoint file"),
                                                                              ("C3DM.load", "model file"))
                                           for kind in ["missing"] + CHECKPOINT_KINDS if kind != own])
def test_unreadable_checkpoints_and_model_files_raise_checkpoint_error(files, tmp_path, reader, kind):
    path = bad_checkpoint(kind, files, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError) as error:
        load_checkpoint(path) if reader == "load_checkpoint" else C3DM.load(path)
    assert_names(error, path)


@pytest.mark.parametrize("kind", [k for k in CHECKPOINT_KINDS if k != "checkpoint file"])
def test_resuming_from_an_unreadable_checkpoint_raises_checkpoint_error(car, files, tmp_path, kind):
    path = bad_checkpoint(kind, files, tmp_path / "bad.pt")
    before = path.read_bytes()
    with pytest.raises(CheckpointError) as error:
        train_c3dm(car.data, car.teacher, tiny_config(car.data, car.D, checkpoint_path=str(path)))
    assert_names(error, path)
    assert path.read_bytes() == before  # the refused file is not overwritten


def edited_checkpoint(files, path, edit):
    state = torch.load(files.checkpoint, weights_only=True)
    edit(state)
    torch.save(state, path)
    return path


MALFORMED = {
    "step is a string": lambda s: s.update(step="2"),
    "history is not a list": lambda s: s.update(history={"total": 1.0}),
    "model entry without weights": lambda s: s["model"].pop("state_dict"),
    "weights of another shape": lambda s: s["model"]["state_dict"].update(
        {k: v[:1] for k, v in s["model"]["state_dict"].items() if v.dim() and v.shape[0] > 1}),
    "optimiser state of another model": lambda s: s["optimiser"]["param_groups"][0].update(params=[0]),
    "sampler state not a generator state": lambda s: s["sampler"].update(generator=torch.zeros(3)),
}


@pytest.mark.parametrize("kind", sorted(MALFORMED))
def test_resuming_from_a_malformed_checkpoint_raises_checkpoint_error(car, files, tmp_path, kind):
    path = edited_checkpoint(files, tmp_path / "bad.pt", MALFORMED[kind])
    with pytest.raises(CheckpointError) as error:
        train_c3dm(car.data, car.teacher, tiny_config(car.data, car.D, checkpoint_path=str(path)))
    assert_names(error, path)


NPZ_KINDS = ["empty", "truncated", "text", "npy", "pickle", "torch tensor", "damaged member"]


@pytest.mark.parametrize("kind", ["missing", "npz of other keys", "torch dict of other keys"] + NPZ_KINDS)
def test_unreadable_dataset_files_raise_dataset_file_error(files, tmp_path, kind):
    path = put(tmp_path / "bad.npz", bad_bytes(kind, files.dataset.read_bytes()))
    with pytest.raises(DatasetFileError) as error:
        SyntheticDataset.load(path)
    assert_names(error, path)


def rewritten(files, tmp_path, **changes):
    """A copy of the saved dataset with some arrays replaced (None: removed)."""
    with np.load(files.dataset) as data:
        arrays = {k: data[k] for k in data.files}
    arrays = {k: v for k, v in {**arrays, **changes}.items() if v is not None}
    path = tmp_path / "edited.npz"
    np.savez(path, **arrays)
    return path


DATASET_EDITS = {
    "no metadata": dict(__meta__=None),
    "metadata not JSON": dict(__meta__=np.array("{camera: perspective")),
    "metadata a number": dict(__meta__=np.array(3.0)),
    "metadata without camera": dict(__meta__=np.array('{"image_size": 32}')),
    "no images": dict(image=None),
    "arrays of different lengths": dict(keypoints=np.zeros((3, 14, 2), np.float32)),
}


@pytest.mark.parametrize("kind", sorted(DATASET_EDITS))
def test_dataset_files_without_what_save_writes_raise_dataset_file_error(files, tmp_path, kind):
    path = rewritten(files, tmp_path, **DATASET_EDITS[kind])
    with pytest.raises(DatasetFileError) as error:
        SyntheticDataset.load(path)
    assert_names(error, path)


@pytest.mark.parametrize("name, kind", [("annotations.npz", "missing")] + [  # ground_truth.npz is optional
    (name, kind) for name in ("annotations.npz", "ground_truth.npz") for kind in ["npz of other keys"] + NPZ_KINDS])
def test_unreadable_user_data_files_raise_user_data_error(files, tmp_path, name, kind):
    folder = tmp_path / "copy"
    shutil.copytree(files.folder, folder)
    path = put(folder / name, bad_bytes(kind, (files.folder / name).read_bytes()))
    with pytest.raises(UserDataError) as error:
        load_user_dataset(folder)
    assert_names(error, path)


# ----------------------------------------------------------------------------- resume and checkpoint folder


def face_run():
    data, teacher, D = tiny_run("face", 8)
    return data, teacher, tiny_config(data, D)


MISMATCHES = {  # name: (a change of the run, the field the refusal must name)
    "network widths": (lambda c: dict(model=default_model_config(c.data[0], c.D, **{**TINY, "widths": (8, 8, 16, 16)})),
                       "model.widths"),
    "optimiser": (lambda c: dict(optimiser="sgd"), "optimiser"),
    "learning rate": (lambda c: dict(lr=3e-4), "lr"),
    "loss weight": (lambda c: dict(weights=LossWeights(mask_samples=100, percep_pixels=None, w_percep=1.0)),
                    "weights.w_percep"),
    "features": (lambda c: dict(features="photometric"), "features"),
    "seed": (lambda c: dict(seed=1), "seed"),
    "batch size": (lambda c: dict(batch_size=3), "batch_size"),
    "optimiser, where only the weights may change": (lambda c: dict(optimiser="sgd", resume_may_change=("weights",)),
                                                     "optimiser"),
    "another number of images": ("subset", "data.samples"),
    "face data on a car checkpoint": ("face", "data.category"),
}


@pytest.mark.parametrize("kind", list(MISMATCHES))
def test_a_resume_that_does_not_match_the_checkpoint_is_refused_naming_the_field(car, files, tmp_path, kind):
    change, field = MISMATCHES[kind]
    path = tmp_path / "run.pt"
    path.write_bytes(files.checkpoint.read_bytes())
    data, teacher, config = car.data, car.teacher, tiny_config(car.data, car.D)
    if change == "face":
        data, teacher, config = face_run()
    elif change == "subset":
        data = car.data.subset(range(8))
        teacher = SimpleNamespace(basis=car.teacher.basis, alpha=car.teacher.alpha[:8], R=car.teacher.R[:8])
    else:
        config = tiny_config(car.data, car.D, **change(car))
    config = dataclasses.replace(config, checkpoint_path=str(path), max_steps=4)
    with pytest.raises(CheckpointError) as error:
        train_c3dm(data, teacher, config)
    assert_names(error, path)
    assert f"{field}:" in str(error.value), str(error.value)
    assert path.read_bytes() == files.checkpoint.read_bytes()  # the checkpoint is kept


def test_a_resume_may_change_the_stopping_rule_and_checkpointing(car, files, tmp_path):
    """The fields a resume may change do not make it refused (bit-identity: tests/test_train.py)."""
    path = tmp_path / "run.pt"
    path.write_bytes(files.checkpoint.read_bytes())
    model = train_c3dm(car.data, car.teacher, tiny_config(car.data, car.D, checkpoint_path=str(path), max_steps=3,
                                                          checkpoint_every=7))
    assert len(model.history) == 3 and load_checkpoint(path)["step"] == 3


def test_a_resume_may_change_the_fields_it_names(car, files, tmp_path):
    """A staged schedule: the checkpoint's run had other loss weights (notebook 08)."""
    path = tmp_path / "run.pt"
    path.write_bytes(files.checkpoint.read_bytes())
    weights = LossWeights(mask_samples=100, percep_pixels=None, w_mask=1.0, w_percep=0.0)
    config = tiny_config(car.data, car.D, checkpoint_path=str(path), max_steps=3, weights=weights,
                         resume_may_change=("weights",))
    model = train_c3dm(car.data, car.teacher, config)
    assert len(model.history) == 3 and "mask" in model.history[-1] and "mask" not in model.history[0]


@pytest.mark.parametrize("bad", [("model",), ("max_steps",), ("no such field",), "weights"])
def test_resume_may_change_names_fields_that_a_resume_compares(car, tmp_path, bad):
    config = tiny_config(car.data, car.D, checkpoint_path=str(tmp_path / "run.pt"), resume_may_change=bad)
    with pytest.raises(ValueError, match="resume_may_change"):
        train_c3dm(car.data, car.teacher, config)


def unwritable(kind: str, tmp_path: Path) -> Path:
    if kind == "folder missing":
        return tmp_path / "no such folder" / "run.pt"
    if kind == "folder is a file":
        (tmp_path / "file").write_text("x")
        return tmp_path / "file" / "run.pt"
    if kind == "path is a folder":
        (tmp_path / "runs").mkdir()
        return tmp_path / "runs"
    if kind == "read-only folder":
        if os.geteuid() == 0:
            pytest.skip("root writes into read-only folders")
        folder = tmp_path / "read-only"
        folder.mkdir()
        folder.chmod(0o555)
        return folder / "run.pt"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["folder missing", "folder is a file", "path is a folder", "read-only folder"])
def test_an_unwritable_checkpoint_path_fails_before_the_first_step(car, tmp_path, monkeypatch, kind):
    path = unwritable(kind, tmp_path)

    def no_step(*args, **kwargs):
        raise AssertionError("a training step ran before the checkpoint path was checked")

    monkeypatch.setattr(train_module, "step_terms", no_step)
    with pytest.raises(CheckpointError) as error:
        train_c3dm(car.data, car.teacher, tiny_config(car.data, car.D, checkpoint_path=str(path)))
    assert "checkpoint_path" in str(error.value) and str(path) in str(error.value), str(error.value)


# ----------------------------------------------------------------------------- user-data folders


def bad_samples(car, kind):
    rows = [dict(car.data[i]) for i in range(4)]
    if kind == "empty mask":
        rows[2]["mask"] = torch.zeros_like(rows[2]["mask"])
    elif kind == "visible keypoint outside":
        rows[1]["keypoints"] = rows[1]["keypoints"] + 100.0
        rows[1]["keypoint_visibility"] = torch.ones_like(rows[1]["keypoint_visibility"])
    elif kind == "missing mask":
        del rows[3]["mask"]
    elif kind == "other camera":
        rows[1]["camera"] = "orthographic"
    elif kind == "intrinsics (3, 4)":
        rows[2]["intrinsics"] = torch.zeros(3, 4)
    elif kind == "image side not divisible by 16":
        rows = [dict(s) for s in make_dataset("sphere", 2, seed=0, image_size=24)]
    elif kind == "no samples":
        rows = []
    else:
        raise AssertionError(kind)
    return rows


SAMPLE_FAULTS = {"empty mask": "dataset[2]", "visible keypoint outside": "dataset[1]", "missing mask": "dataset[3]",
                 "other camera": "dataset[1]", "intrinsics (3, 4)": "dataset[2]",
                 "image side not divisible by 16": "dataset[0]", "no samples": "dataset"}


@pytest.mark.parametrize("kind", list(SAMPLE_FAULTS))
def test_save_user_dataset_checks_before_writing_and_leaves_nothing(car, tmp_path, kind):
    target = tmp_path / "new" / "faces"
    with pytest.raises(UserDataError) as error:
        save_user_dataset(bad_samples(car, kind), target)
    assert SAMPLE_FAULTS[kind] in str(error.value) and str(target) in str(error.value), str(error.value)
    assert not (tmp_path / "new").exists()  # nothing written, not even the parent
    save_user_dataset(car.data.subset(range(2)), target)  # a re-run is not refused
    assert len(load_user_dataset(target)) == 2


def test_a_failed_folder_write_leaves_no_folder(car, tmp_path, monkeypatch):
    from minic3dm import userdata
    calls = []

    def failing_png(path, image):
        calls.append(path)
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        real_png(path, image)

    real_png = userdata.save_png
    monkeypatch.setattr(userdata, "save_png", failing_png)
    with pytest.raises(OSError, match="No space"):
        save_user_dataset(car.data.subset(range(4)), tmp_path / "faces")
    assert list(tmp_path.iterdir()) == []  # neither the folder nor its temporary
    monkeypatch.setattr(userdata, "save_png", real_png)
    save_user_dataset(car.data.subset(range(4)), tmp_path / "faces")
    assert len(load_user_dataset(tmp_path / "faces")) == 4


# ----------------------------------------------------------------------------- writers killed mid-write

PRELUDE = """
import sys, time
from pathlib import Path
marker = Path(sys.argv[1])
sys.path.insert(0, sys.argv[2])
def pause():  # part of the new bytes is on disk: tell the test, wait for SIGKILL
    marker.write_text("mid-write")
    time.sleep(300)
"""
HARNESS = {
    "data_synth generate": """
import zipfile
real = zipfile.ZipFile.writestr
def writestr(self, *args, **kwargs):
    real(self, *args, **kwargs)
    self.fp.flush()
    pause()
zipfile.ZipFile.writestr = writestr
from data_synth.__main__ import main
main(["generate", "--category", "sphere", "--n", "3", "--image-size", "16", "--seed", "1", "--out", sys.argv[3]])
""",
    "train_c3dm checkpoint": """
import io, torch
real = torch.save
def save(obj, f, *args, **kwargs):
    buffer = io.BytesIO()
    real(obj, buffer)
    with open(f, "wb") as out:
        out.write(buffer.getvalue()[: len(buffer.getvalue()) // 2])
    pause()
torch.save = save
from test_bad_files import tiny_config, tiny_run
from minic3dm.train import train_c3dm
data, teacher, D = tiny_run()
train_c3dm(data, teacher, tiny_config(data, D, checkpoint_path=sys.argv[3], max_steps=4, checkpoint_every=1))
""",
    "save_user_dataset": """
from minic3dm import userdata
from data_synth import make_dataset
real, calls = userdata.save_png, []
def save_png(path, image):
    real(path, image)
    calls.append(path)
    if len(calls) == 3:
        pause()
userdata.save_png = save_png
userdata.save_user_dataset(make_dataset("sphere", 4, seed=0, image_size=16), sys.argv[3])
""",
}


def kill_mid_write(writer: str, target: Path, tmp_path: Path) -> None:
    """Runs ``HARNESS[writer]`` writing ``target`` and SIGKILLs it once it is mid-write."""
    marker = tmp_path / "mid-write"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    script = textwrap.dedent(PRELUDE) + textwrap.dedent(HARNESS[writer])
    process = subprocess.Popen([sys.executable, "-c", script, str(marker), str(REPO / "tests"), str(target)],
                               env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while not marker.exists():
            if process.poll() is not None:
                raise AssertionError(f"the writer ended before the pause: {process.stdout.read().decode()[-2000:]}")
            assert time.monotonic() < deadline, "the writer never reached its write"
            time.sleep(0.05)
        os.kill(process.pid, signal.SIGKILL)
        process.wait(timeout=30)
    finally:
        if process.poll() is None:
            os.kill(process.pid, signal.SIGKILL)
            process.wait()
    assert process.returncode == -signal.SIGKILL


@pytest.mark.slow
def test_data_synth_generate_killed_mid_write_keeps_the_previous_file(tmp_path):
    target = tmp_path / "data.npz"
    make_dataset("sphere", 2, seed=0, image_size=16).save(target)
    before = target.read_bytes()
    kill_mid_write("data_synth generate", target, tmp_path)
    assert target.read_bytes() == before
    assert len(SyntheticDataset.load(target)) == 2


@pytest.mark.slow
def test_a_checkpoint_save_killed_mid_write_keeps_the_previous_checkpoint(car, files, tmp_path):
    target = tmp_path / "run.pt"
    target.write_bytes(files.checkpoint.read_bytes())  # 2 steps; the killed run resumes it towards 4
    kill_mid_write("train_c3dm checkpoint", target, tmp_path)
    assert target.read_bytes() == files.checkpoint.read_bytes()
    resumed = train_c3dm(car.data, car.teacher, tiny_config(car.data, car.D, checkpoint_path=str(target), max_steps=3))
    straight = train_c3dm(car.data, car.teacher, tiny_config(car.data, car.D, max_steps=3))
    assert resumed.history == straight.history  # nothing lost: the run goes on as if never killed


@pytest.mark.slow
def test_save_user_dataset_killed_mid_write_leaves_no_folder(tmp_path):
    target = tmp_path / "spheres"
    kill_mid_write("save_user_dataset", target, tmp_path)
    assert not target.exists()
    save_user_dataset(make_dataset("sphere", 4, seed=0, image_size=16), target)  # a re-run is not refused
    assert len(load_user_dataset(target)) == 4
