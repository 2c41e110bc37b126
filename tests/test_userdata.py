"""Tests of minic3dm.userdata: a data_synth dataset written in the on-disk format loads back as
the same tensors, broken folders raise named errors, and C3DM trains on the loaded data."""
import math
import shutil

import numpy as np
import pytest
import torch
from PIL import Image

from data_synth import make_dataset
from minic3dm.losses import LossWeights
from minic3dm.model import C3DMConfig
from minic3dm.nrsfm import C3DPOConfig, fit_c3dpo
from minic3dm.geometry import unproject_orthographic
from minic3dm.sampling import REQUIRED_KEYS, check_samples
from minic3dm.train import TrainConfig, train_c3dm
from minic3dm.userdata import UserDataError, load_user_dataset, save_user_dataset


@pytest.fixture(scope="module")
def synthetic():
    return make_dataset("face", 8, seed=5, image_size=32, n_instances=4, keypoint_dropout=0.2)


@pytest.fixture(scope="module")
def folder(synthetic, tmp_path_factory):
    path = tmp_path_factory.mktemp("userdata") / "faces"
    save_user_dataset(synthetic, path)
    return path


def broken_copy(folder, tmp_path):
    """A copy of the dataset folder to damage."""
    target = tmp_path / "copy"
    shutil.copytree(folder, target)
    return target


def rewrite_annotations(path, **changes):
    with np.load(path / "annotations.npz") as data:
        arrays = {k: data[k] for k in data.files}
    arrays.update(changes)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    np.savez(path / "annotations.npz", **arrays)


def test_round_trip_gives_the_same_tensors(synthetic, folder):
    loaded = load_user_dataset(folder)
    assert len(loaded) == len(synthetic) and loaded.camera == "orthographic"
    assert sorted(p.name for p in folder.iterdir()) == ["annotations.npz", "ground_truth.npz", "images", "masks"]
    for n in range(len(synthetic)):
        a, b = synthetic[n], loaded[n]
        assert set(REQUIRED_KEYS) <= set(b)
        quantised = (a["image"] * 255).round().to(torch.uint8).float() / 255  # PNG stores 8 bits
        assert torch.equal(b["image"], quantised)
        for key in ("mask", "keypoints", "keypoint_visibility", "intrinsics", "instance_id", "depth", "kappa"):
            assert b[key].dtype == a[key].dtype, key
            assert torch.equal(b[key], a[key]), key
        assert b["camera"] == a["camera"]
    assert not all(loaded[n]["keypoint_visibility"].all() for n in range(len(loaded)))  # dropout survived
    check_samples(loaded)


def test_split_keeps_instances_apart(folder):
    train, test = load_user_dataset(folder).split(0.25, seed=0)
    ids = lambda d: {int(s["instance_id"]) for s in d}
    assert len(train) + len(test) == 8 and ids(train).isdisjoint(ids(test)) and len(ids(test)) == 1


def test_missing_files_are_named(folder, tmp_path):
    with pytest.raises(UserDataError, match="no such dataset folder"):
        load_user_dataset(tmp_path / "nowhere")
    path = broken_copy(folder, tmp_path)
    (path / "masks" / "000003.png").unlink()
    with pytest.raises(UserDataError, match=r"000003\.png: missing mask"):
        load_user_dataset(path)
    shutil.rmtree(path / "masks")
    with pytest.raises(UserDataError, match="masks: missing folder"):
        load_user_dataset(path)
    (path / "masks").mkdir()
    (path / "annotations.npz").unlink()
    with pytest.raises(UserDataError, match=r"annotations\.npz: missing file"):
        load_user_dataset(path)


def test_mismatched_sizes_are_named(folder, tmp_path):
    path = broken_copy(folder, tmp_path)
    Image.new("L", (48, 48), 255).save(path / "masks" / "000002.png")
    with pytest.raises(UserDataError, match=r"000002\.png: is 48 x 48, its image is 32 x 32"):
        load_user_dataset(path)
    Image.new("RGB", (48, 48)).save(path / "images" / "000001.png")
    with pytest.raises(UserDataError, match=r"000001\.png: is 48 x 48, but the first image is 32 x 32"):
        load_user_dataset(path)
    path = broken_copy(folder, tmp_path / "b")
    for kind in ("images", "masks"):
        for p in (path / kind).glob("*.png"):
            Image.open(p).resize((40, 32)).save(p)
    with pytest.raises(UserDataError, match="square with a side divisible by 16"):
        load_user_dataset(path)


def test_keypoints_outside_the_image_are_named(folder, tmp_path):
    path = broken_copy(folder, tmp_path)
    with np.load(path / "annotations.npz") as data:
        kp, vis = data["keypoints"].copy(), data["visibility"]
    n, j = np.argwhere(vis)[5]
    kp[n, j] = (32.0, 3.0)  # x = W is outside (0 <= x < W)
    rewrite_annotations(path, keypoints=kp)
    with pytest.raises(UserDataError, match=f"visible keypoint {j} of image '{n:06d}'.*outside the image"):
        load_user_dataset(path)
    kp[n, j] = np.nan
    rewrite_annotations(path, keypoints=kp, visibility=np.where(np.arange(len(vis))[:, None] == n, False, vis))
    assert load_user_dataset(path)[int(n)]["keypoints"][j].tolist() == [0.0, 0.0]  # invisible NaN is fine


def test_wrong_shapes_and_values_are_named(folder, tmp_path):
    path = broken_copy(folder, tmp_path)
    with np.load(path / "annotations.npz") as data:
        kp, vis = data["keypoints"], data["visibility"]
    cases = [
        (dict(keypoints=kp[:, :, :1]), r"'keypoints' must have shape \(8, \?, 2\)"),
        (dict(keypoints=kp[:5]), r"'keypoints' must have shape \(8, \?, 2\)"),
        (dict(visibility=vis[:, :-1]), r"'visibility' must have shape \(8, %d\)" % vis.shape[1]),
        (dict(visibility=vis.astype(np.float32)), "'visibility' must be a bool array"),
        (dict(visibility=None), "has no array 'visibility'"),
        (dict(intrinsics=np.eye(4)), r"'intrinsics' must have shape \(3, 3\) or \(8, 3, 3\)"),
        (dict(camera=np.array("fisheye")), "'camera' must be one of"),
        (dict(camera=np.array("perspective"), intrinsics=None), "'intrinsics' .* is required for a perspective"),
        (dict(instance_ids=np.zeros(3, np.int64)), r"'instance_ids' must have shape \(8,\)"),
    ]
    for change, message in cases:
        rewrite_annotations(path, **change)
        with pytest.raises(UserDataError, match=message):
            load_user_dataset(path)
        shutil.copy(folder / "annotations.npz", path / "annotations.npz")
    Image.new("L", (32, 32), 0).save(path / "masks" / "000000.png")
    with pytest.raises(UserDataError, match="no foreground pixel"):
        load_user_dataset(path)
    assert issubclass(UserDataError, ValueError)


def test_defaults_for_optional_arrays(folder, tmp_path):
    path = broken_copy(folder, tmp_path)
    rewrite_annotations(path, intrinsics=None, camera=None, instance_ids=None)
    (path / "ground_truth.npz").unlink()
    data = load_user_dataset(path)
    s = data[3]
    assert s["camera"] == "orthographic" and int(s["instance_id"]) == 3 and "depth" not in s
    assert torch.equal(s["intrinsics"], torch.tensor([[32 / 3, 0, 16], [0, 32 / 3, 16], [0, 0, 1]]))


def test_save_refuses_a_non_empty_folder(synthetic, folder):
    with pytest.raises(ValueError, match="not empty"):
        save_user_dataset(synthetic, folder)


def test_trains_a_few_steps_on_loaded_data(folder):
    data = load_user_dataset(folder)
    kp = torch.stack([s["keypoints"] for s in data])
    vis = torch.stack([s["keypoint_visibility"] for s in data])
    K = torch.stack([s["intrinsics"] for s in data])
    teacher = fit_c3dpo(unproject_orthographic(kp, K), vis, "orthographic", n_basis=3, progress=False,
                        config=C3DPOConfig(n_steps=20, n_refine_steps=20, batch_size=8, hidden=32, n_layers=1))
    model_config = C3DMConfig(D=3, image_size=32, camera_model="orthographic",
                              intrinsics=tuple(map(tuple, K[0].tolist())), widths=(8, 16, 16, 16), fused_channels=8,
                              head_hidden=16, mlp_hidden=16, D_beta=4)
    config = TrainConfig(batch_size=4, max_steps=3, seed=0, model=model_config, progress=False,
                         weights=LossWeights(mask_samples=100))
    model = train_c3dm(data, teacher, config)
    assert len(model.history) == 3 and all(math.isfinite(h["total"]) for h in model.history)
    out = model.reconstruct(torch.stack([data[0]["image"]]), torch.stack([data[0]["mask"]]))
    assert torch.isfinite(out.points).all()
