"""Bad input at every public entry point gets a named error, never a raw torch / numpy traceback.

One section per class of bad input: samples and images, keypoints and cameras, options and
devices, commands. Every case asserts the error type (``ValueError`` or its subclass
``UserDataError``; exit code 2 from argparse for the commands) and that the message names the
argument, the sample (by its dataset index) or the file. The corrupted sample is never the
first, so that a message naming index 0 or a batch position would fail.
"""
import math
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from data_synth import Camera, Category, get_category, make_dataset
from data_synth import __main__ as data_synth_cli
from data_synth.dataset import MAX_IMAGE_SIZE, MAX_JITTER_FRACTION, _check_device
from minic3dm import course, demo
from minic3dm.nrsfm import C3DPOConfig
from minic3dm.sampling import check_samples
from minic3dm.teacher import fit_teacher
from minic3dm.train import TrainConfig, train_c3dm
from minic3dm.userdata import UserDataError, load_user_dataset, save_user_dataset
from minic3dm.nrsfm import fit_c3dpo
from minic3dm.validation import check_device

BAD = 2  # the index of the corrupted sample
NO_CUDA = "cuda" if not torch.cuda.is_available() else "cuda:99"  # a CUDA device this machine lacks
COURSE_FIXTURE = Path(__file__).parent / "fixtures" / "exercises_solution.ipynb"


@pytest.fixture(scope="module")
def rendered():
    return make_dataset("sphere", 4, seed=0, image_size=32)


@pytest.fixture
def samples(rendered):
    """Four fresh sample dicts (tests may damage them)."""
    return [rendered[i] for i in range(len(rendered))]


@pytest.fixture(scope="module")
def folder(rendered, tmp_path_factory):
    path = tmp_path_factory.mktemp("userdata") / "spheres"
    save_user_dataset(rendered, path, ground_truth=False)
    return path


def damaged_copy(folder, tmp_path) -> Path:
    target = tmp_path / "copy"
    shutil.copytree(folder, target)
    return target


def teacher_for(samples, D: int = 1):
    """A teacher of the right shapes; the data checks run before it is used."""
    N, K = len(samples), samples[0]["keypoints"].shape[0]
    return SimpleNamespace(basis=torch.zeros(D + 1, K, 3), alpha=torch.zeros(N, D), R=torch.eye(3).expand(N, 3, 3))


def run_check_samples(samples):
    check_samples(samples)


def run_train_c3dm(samples):
    train_c3dm(samples, teacher_for(samples), TrainConfig(batch_size=2, max_steps=1, progress=False))


def run_fit_teacher(samples):
    fit_teacher(samples, n_basis=1, config=C3DPOConfig(n_steps=2, n_refine_steps=2))


SAMPLE_ENTRY_POINTS = {"check_samples": (run_check_samples, "dataset"), "train_c3dm": (run_train_c3dm, "dataset")}
TEACHER_ENTRY_POINTS = {**SAMPLE_ENTRY_POINTS, "fit_teacher": (run_fit_teacher, "samples")}


def exits_with_usage_error(main, argv, capsys) -> str:
    """Runs a command's ``main(argv)``; asserts argparse's exit code 2; returns its stderr."""
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


# ----------------------------------------------------------------------------- samples and images


def _set(key, change):
    def apply(sample):
        sample[key] = change(sample[key].clone())
    return apply


def _one_pixel_mask(mask):
    mask[:] = False
    mask[0, 5, 5] = True
    return mask


def _nan_pixel(image):
    image[1, 4, 7] = float("nan")
    return image


IMAGE_DAMAGE = {
    "nan pixel": (_set("image", _nan_pixel), r"\['image'\] has NaN or infinite pixels"),
    "0-255 image": (_set("image", lambda im: im * 255), r"\['image'\] must lie in \[0, 1\], got values in"),
    "uint8 image": (_set("image", lambda im: (im * 255).to(torch.uint8)),
                    r"\['image'\] must be float32 .*got torch.uint8 \(divide 8-bit images by 255\)"),
    "float64 image": (_set("image", lambda im: im.double()), r"\['image'\] must be float32"),
    "numpy image": (lambda s: s.update(image=s["image"].numpy()), r"\['image'\] must be a torch.Tensor"),
    "one-pixel mask": (_set("mask", _one_pixel_mask), r"\['mask'\] has 1 foreground pixel\(s\), too few"),
    "empty mask": (_set("mask", lambda m: torch.zeros_like(m)), r"\['mask'\] has no foreground pixel"),
}


@pytest.mark.parametrize("entry", SAMPLE_ENTRY_POINTS)
@pytest.mark.parametrize("damage", IMAGE_DAMAGE)
def test_bad_images_and_masks_are_named_by_dataset_index(samples, entry, damage):
    run, name = SAMPLE_ENTRY_POINTS[entry]
    corrupt, message = IMAGE_DAMAGE[damage]
    corrupt(samples[BAD])
    with pytest.raises(ValueError, match=rf"{name}\[{BAD}\]" + message):
        run(samples)


def _save_16_bit(path: Path):
    grey = np.asarray(Image.open(path).convert("L"), dtype=np.uint16) * 257
    Image.fromarray(grey).save(path)
    assert Image.open(path).mode.startswith("I;16")


def _jpeg_named_png(path: Path):
    Image.open(path).convert("RGB").save(path, format="JPEG")


def _extra_jpg(path: Path):
    Image.open(path).convert("RGB").save(path.with_suffix(".jpg"), format="JPEG")


FILE_DAMAGE = {  # (folder, what to do to its second file, the message)
    "16-bit image": ("images", _save_16_bit, r"images/000001\.png: a 16-bit PNG"),
    "16-bit mask": ("masks", _save_16_bit, r"masks/000001\.png: a 16-bit PNG"),
    "jpeg named .png": ("images", _jpeg_named_png, r"images/000001\.png: not a PNG file"),
    ".jpg in images/": ("images", _extra_jpg, r"images: holds files that are not \.png images: \['000001\.jpg'\]"),
}


@pytest.mark.parametrize("damage", FILE_DAMAGE)
def test_images_that_cannot_be_read_exactly_are_refused_with_the_file_name(folder, tmp_path, damage):
    sub, corrupt, message = FILE_DAMAGE[damage]
    root = damaged_copy(folder, tmp_path)
    corrupt(root / sub / "000001.png")
    with pytest.raises(UserDataError, match=message):
        load_user_dataset(root)


# ----------------------------------------------------------------------------- keypoints and cameras


def _drop(key):
    return lambda sample: sample.pop(key)


def _intrinsics(change):
    def apply(sample):
        K = sample["intrinsics"].clone()
        change(K)
        sample["intrinsics"] = K
    return apply


def _fewer_keypoints(sample):
    sample["keypoints"], sample["keypoint_visibility"] = sample["keypoints"][:-1], sample["keypoint_visibility"][:-1]


KEYPOINT_DAMAGE = {
    "missing key": (_drop("keypoint_visibility"), r" is missing keys \['keypoint_visibility'\]"),
    "other K": (_fewer_keypoints, r"\['keypoints'\] has 5 keypoints, \w+\[0\] has 6"),
    "nan keypoint": (_set("keypoints", lambda kp: kp.index_fill_(0, torch.tensor([3]), float("nan"))),
                     r"\['keypoints'\] must be finite"),
    "integer keypoints": (_set("keypoints", lambda kp: kp.long()), r"\['keypoints'\] must be finite floats"),
    "keypoints (K, 3)": (_set("keypoints", lambda kp: torch.cat([kp, kp[:, :1]], 1)),
                         r"\['keypoints'\] must have shape \(K, 2\), got \(6, 3\)"),
    "float visibility": (_set("keypoint_visibility", lambda v: v.float()), r"\['keypoint_visibility'\] must be bool"),
    "singular intrinsics": (_intrinsics(lambda K: K.zero_()), r"\['intrinsics'\] must have the form"),
    "K[2, 2] = 0": (_intrinsics(lambda K: K[2, 2].zero_()), r"\['intrinsics'\] must have the form"),
    "zero focal": (_intrinsics(lambda K: K[1, 1].zero_()), r"\['intrinsics'\] must have positive focal lengths"),
    "nan intrinsics": (_intrinsics(lambda K: K[0, 2].fill_(float("nan"))), r"\['intrinsics'\] must be finite"),
    "other camera": (lambda s: s.update(camera="perspective"), r"\['camera'\]"),
}


@pytest.mark.parametrize("entry", TEACHER_ENTRY_POINTS)
@pytest.mark.parametrize("damage", KEYPOINT_DAMAGE)
def test_bad_keypoints_and_intrinsics_are_named_by_sample_index(samples, entry, damage):
    run, name = TEACHER_ENTRY_POINTS[entry]
    corrupt, message = KEYPOINT_DAMAGE[damage]
    corrupt(samples[BAD])
    with pytest.raises(ValueError, match=rf"{name}\[{BAD}\]({message})"):
        run(samples)


@pytest.mark.parametrize("K, message", [
    ([[11.0, 0, 16], [0, 11, 16], [0, 0, 0]], "must have the form"),
    ([[0.0, 0, 0], [0, 0, 0], [0, 0, 0]], "must have the form"),
    ([[-11.0, 0, 16], [0, 11, 16], [0, 0, 1]], "must have positive focal lengths"),
    ([[11.0, 0, np.nan], [0, 11, 16], [0, 0, 1]], "must be finite"),
    ([["a", "b", "c"]] * 3, "must be a numeric array"),
])
def test_user_intrinsics_are_checked_at_load(folder, tmp_path, K, message):
    root = damaged_copy(folder, tmp_path)
    with np.load(root / "annotations.npz") as data:
        arrays = {k: data[k] for k in data.files}
    np.savez(root / "annotations.npz", **{**arrays, "intrinsics": np.array(K)})
    with pytest.raises(UserDataError, match=rf"annotations\.npz: 'intrinsics' {message}"):
        load_user_dataset(root)


@pytest.mark.parametrize("point, message", [
    ("centroid", "lies at the mesh's centroid"),
    ([np.nan, 0.0, 1.0], "must be finite"),
    ([1.0, 0.0], r"must be a \(3,\) point, got shape \(2,\)"),
    ([[1.0, 0.0, 0.0]], r"must be a \(3,\) point, got shape \(1, 3\)"),
    ("nose", r"must be a \(3,\) point, got 'nose'"),
])
def test_from_mesh_refuses_keypoints_without_a_direction(point, message):
    mesh = trimesh.creation.icosphere(subdivisions=1)
    point = mesh.center_mass if isinstance(point, str) and point == "centroid" else point
    with pytest.raises(ValueError, match=rf"keypoint 'tip' {message}"):
        Category.from_mesh(mesh, keypoints={"top": [0.0, 0.0, 1.0], "tip": point})


# ----------------------------------------------------------------------------- options and devices


BAD_DEVICES = ["nope", NO_CUDA, "meta", 3]


def _make_dataset_on(device, samples):
    make_dataset("sphere", 2, seed=0, image_size=16, device=device)


def _train_config_on(device, samples):
    TrainConfig(device=device)


def _train_c3dm_on(device, samples):
    config = TrainConfig(batch_size=2, max_steps=1, progress=False)
    config.device = device  # a dataclass can be changed after its checks ran
    train_c3dm(samples, teacher_for(samples), config)


def _fit_c3dpo_on(device, samples):
    fit_c3dpo(torch.zeros(4, 5, 2), None, device=device, progress=False)


DEVICE_ENTRY_POINTS = {"make_dataset": _make_dataset_on, "TrainConfig": _train_config_on,
                       "train_c3dm": _train_c3dm_on, "fit_c3dpo": _fit_c3dpo_on}


@pytest.mark.parametrize("device", BAD_DEVICES, ids=str)
@pytest.mark.parametrize("entry", DEVICE_ENTRY_POINTS)
def test_an_unavailable_device_is_one_clear_error(entry, device, samples):
    message = rf"device.*{repr(str(device))}" if isinstance(device, str) else rf"device.*got {device!r}"
    with pytest.raises(ValueError, match=message):
        DEVICE_ENTRY_POINTS[entry](device, samples)


@pytest.mark.parametrize("device", [d for d in BAD_DEVICES if isinstance(d, str)])
def test_the_demo_names_an_unavailable_device(device, capsys):
    err = exits_with_usage_error(demo.parse_args, ["--device", device], capsys)
    assert "argument --device" in err and repr(device) in err


@pytest.mark.parametrize("device", ["cpu", "cpu:0", torch.device("cpu"), "cuda", "cuda:0", "cuda:99", "mps", "nope",
                                    "meta", "xla", 3, None, ""], ids=str)
def test_data_synth_and_minic3dm_agree_on_devices(device):
    """data_synth keeps its own copy of the device check (it must not import minic3dm)."""
    def refused(check) -> bool:
        try:
            check(device)
        except ValueError:
            return True
        return False
    expected = device is not None and refused(check_device)  # None is the renderer's CPU default
    assert refused(_check_device) == expected


@pytest.mark.parametrize("field, value", [
    ("max_steps", True), ("max_steps", 2.0), ("seed", "0"), ("seed", True), ("seed", -1), ("batch_size", True),
    ("lr", True), ("lr", math.inf), ("max_minutes", math.inf), ("max_minutes", math.nan), ("progress", "yes"),
    ("inverse_propensity", 1), ("weights", {"w_pr": 1.0}), ("model", {"D": 3}), ("fresh_pool", False),
    ("dtype", "float16"), ("dtype", torch.float64),
])
def test_train_config_refuses_bools_strings_and_infinities(field, value):
    with pytest.raises(ValueError, match=rf"^{field} must be"):
        TrainConfig(**{field: value})


def test_batch_size_above_the_dataset_size_names_the_option(samples):
    with pytest.raises(ValueError, match=r"config.batch_size is 10, more than the 4 samples .*TrainConfig.batch_size"):
        train_c3dm(samples, teacher_for(samples), TrainConfig(max_steps=1, progress=False))


@pytest.mark.parametrize("teacher, config, message", [
    ("right", {"max_steps": 2}, r"^config must be a TrainConfig .*got dict"),
    (None, TrainConfig(batch_size=2, max_steps=1, progress=False),
     r"^teacher must be a fitted teacher .*got NoneType without basis, alpha, R"),
])
def test_train_c3dm_names_a_config_or_teacher_of_the_wrong_kind(teacher, config, message, samples):
    with pytest.raises(ValueError, match=message):
        train_c3dm(samples, teacher_for(samples) if teacher == "right" else teacher, config)


@pytest.fixture(scope="module")
def tiny_model(rendered):
    from minic3dm.model import C3DM
    from minic3dm.train import default_model_config

    torch.manual_seed(0)
    return C3DM(default_model_config(rendered[0], 1, widths=(4, 4, 4, 4), fused_channels=4, phi_hidden=4,
                                     head_hidden=8, mlp_hidden=8, D_beta=2))


def test_reconstruct_accepts_float64_images_and_casts_them(tiny_model, samples):
    images, masks = torch.stack([s["image"] for s in samples]), torch.stack([s["mask"] for s in samples])
    assert torch.equal(tiny_model.reconstruct(images.double(), masks).depth, tiny_model.reconstruct(images, masks).depth)
    with pytest.raises(ValueError, match=r"^images must be torch.float32 like the model's weights, got torch.float64"):
        tiny_model(images.double(), masks)


@pytest.mark.parametrize("damage, message", [
    ("zero intrinsics", r"^camera K must have the form \[\[f_x, s, c_x\]"),
    ("zero focal length", r"^camera K must have positive focal lengths"),
    ("meta images", r"^images are on meta, the model's weights on cpu"),
    ("meta masks", r"^masks are on meta, the model's weights on cpu"),
    ("meta intrinsics", r"^camera K is on the meta device"),
])
def test_reconstruct_names_singular_intrinsics_and_tensors_without_values(damage, message, tiny_model, samples):
    images, masks = torch.stack([s["image"] for s in samples]), torch.stack([s["mask"] for s in samples])
    K = torch.stack([s["intrinsics"] for s in samples])
    if damage == "zero intrinsics":
        K = torch.zeros_like(K)
    elif damage == "zero focal length":
        K = K.clone()
        K[BAD, 0, 0] = 0.0
    elif damage == "meta intrinsics":
        K = K.to("meta")
    elif damage == "meta images":
        images = images.to("meta")
    else:
        masks = masks.to("meta")
    with pytest.raises(ValueError, match=message):
        tiny_model.reconstruct(images, masks, intrinsics=K)


@pytest.mark.parametrize("options, message", [
    (dict(image_size=100_000), rf"image_size must be an int in \[16, {MAX_IMAGE_SIZE}\], got 100000"),
    (dict(image_size=True), "image_size must be an int >= 16"),
    (dict(mask_noise=3), r"mask_noise must be an int in \[0, image_size // 16 = 2\] pixels"),
    (dict(translation_jitter=10.0), r"translation_jitter must be in \[0, 1\] \(0.25 of the camera distance 4\)"),
    (dict(translation_jitter=math.inf), "translation_jitter must be a finite number"),
])
def test_make_dataset_refuses_options_out_of_range(options, message):
    with pytest.raises(ValueError, match=message):
        make_dataset("sphere", 2, seed=0, **{"image_size": 32, **options})


def test_make_dataset_refuses_an_object_behind_the_camera():
    """A camera closer than the object's radius: no option range can catch it, the render does."""
    mesh = trimesh.creation.icosphere(subdivisions=2)
    category = Category.from_mesh(mesh, camera=Camera("perspective", focal=70.0, image_size=64, distance=0.5))
    with pytest.raises(ValueError, match=r"sample 0: the object reaches behind the camera.*translation_jitter"):
        make_dataset(category, 2, seed=0, image_size=16, translation_jitter=0.1)


@pytest.mark.parametrize("name", ["car", "face", "bird", "sphere"])
def test_the_largest_allowed_jitter_and_mask_noise_keep_every_mask(name):
    """The documented ranges are safe for the built-in categories (the check above never fires)."""
    category = get_category(name)
    data = make_dataset(category, 16, seed=1, image_size=32, mask_noise=2,
                        translation_jitter=MAX_JITTER_FRACTION * category.camera.distance)
    check_samples([data[i] for i in range(len(data))])  # masks survive at the model's map resolution


# ----------------------------------------------------------------------------- commands


@pytest.mark.parametrize("argv, message", [
    (["--minutes", "inf"], "argument --minutes: must be a finite number > 0, got inf"),
    (["--minutes", "nan"], "argument --minutes: must be a finite number > 0, got nan"),
    (["--minutes", "-1"], "argument --minutes: must be a finite number > 0, got -1"),
    (["--batch-size", "1"], "argument --batch-size: must be >= 2"),
    (["--batch-size", "0"], "argument --batch-size: must be > 0"),
    (["--image-size", "100000"], f"argument --image-size: must be a multiple of 16 up to {MAX_IMAGE_SIZE}"),
    (["--out", "FILE"], "argument --out: {tmp}/FILE exists and is not a folder"),
    (["--out", "FILE/sub"], "argument --out: {tmp}/FILE is not a folder"),
])
def test_demo_checks_its_options_before_any_work(argv, message, tmp_path, capsys):
    (tmp_path / "FILE").write_text("not a folder")
    argv = [str(tmp_path / a) if a.startswith("FILE") else a for a in argv]
    assert message.format(tmp=tmp_path) in exits_with_usage_error(demo.parse_args, argv, capsys)


def test_demo_refuses_a_folder_too_small_to_hold_out_and_compare(rendered, tmp_path, capsys):
    save_user_dataset(rendered.subset([0, 1]), tmp_path / "two")
    err = exits_with_usage_error(demo.parse_args, ["--data", str(tmp_path / "two")], capsys)
    assert "argument --data: needs at least 3 instances" in err


class Stop(Exception):
    """Raised after the demo's first training call, to skip its evaluation and figures."""


@pytest.mark.slow
@pytest.mark.parametrize("source, capped", [("n-train", None), ("data", 5)])
def test_demo_caps_the_batch_size_at_the_training_set(source, capped, rendered, tmp_path, capsys, monkeypatch):
    """Own data trains on its training set, so the batch is capped at its size; synthetic data
    trains on the recipe's fresh pools (200 images), so 2 training images cap nothing."""
    torch.set_num_threads(1)
    configs, train = [], demo.fit_c3dm

    def train_then_stop(data, teacher, config, fresh_source=None):
        configs.append(config)
        assert len(train(data, teacher, config, fresh_source=fresh_source).history) == 1  # it trains
        raise Stop

    monkeypatch.setattr(demo, "fit_c3dm", train_then_stop)
    small = ["--steps", "1", "--teacher-steps", "5", "--image-size", "32", "--out", str(tmp_path / "out")]
    if source == "data":
        save_user_dataset(make_dataset("sphere", 6, seed=0, image_size=32), tmp_path / "six")
        argv = small + ["--data", str(tmp_path / "six")]
    else:
        argv = small + ["--category", "face", "--n-train", "2", "--n-test", "2"]
    with pytest.raises(Stop):
        demo.main(argv)
    assert [c.batch_size for c in configs] == [capped or 10]
    printed = capsys.readouterr().out
    if capped:
        assert f"batch size 10 capped at {capped}, the number of training images" in printed
    else:
        assert "capped" not in printed


@pytest.mark.parametrize("command, out, message", [
    ("preview", "grid", "argument --out: must be a .png file, got '{tmp}/grid'"),
    ("preview", "grid.jpg", "argument --out: must be a .png file"),
    ("preview", "missing/grid.png", "argument --out: the folder {tmp}/missing does not exist"),
    ("preview", "folder.png", "argument --out: {tmp}/folder.png is a folder"),
    ("generate", "data.txt", "argument --out: must be a .npz file"),
    ("generate", "missing/data.npz", "argument --out: the folder {tmp}/missing does not exist"),
])
def test_data_synth_commands_check_their_output_path(command, out, message, tmp_path, capsys):
    (tmp_path / "folder.png").mkdir()
    argv = [command, "--category", "sphere", "--n", "2", "--image-size", "16", "--out", str(tmp_path / out)]
    assert message.format(tmp=tmp_path) in exits_with_usage_error(data_synth_cli.main, argv, capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder.png"]  # nothing written


def test_data_synth_preview_writes_the_file_it_names(tmp_path, capsys):
    out = tmp_path / "grid.png"
    data_synth_cli.main(["preview", "--category", "sphere", "--n", "2", "--image-size", "16", "--out", str(out)])
    assert capsys.readouterr().out.strip() == f"wrote {out}"
    assert sorted(tmp_path.iterdir()) == [out]


@pytest.mark.slow
def test_python_m_data_synth_exits_2_without_a_traceback(tmp_path):
    result = subprocess.run([sys.executable, "-m", "data_synth", "generate", "--category", "sphere",
                             "--out", str(tmp_path / "nowhere" / "data.npz")], capture_output=True, text=True)
    assert result.returncode == 2
    assert "argument --out: the folder" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize("case", ["not a notebook", "missing notebook", "unknown kernel", "exercises: not a notebook",
                                  "exercises: --out is a file"])
def test_course_commands_check_notebooks_and_kernels(case, tmp_path, capsys):
    text = tmp_path / "notes.ipynb"
    text.write_text("these are my notes")
    argv, message = {
        "not a notebook": (["check", str(text)], f"{text}: not a Jupyter notebook"),
        "missing notebook": (["check", str(tmp_path / "none.ipynb")], f"no such notebook: {tmp_path / 'none.ipynb'}"),
        "unknown kernel": (["check", str(COURSE_FIXTURE), "--kernel", "nope"],
                           "argument --kernel: no Jupyter kernel named 'nope' (installed:"),
        "exercises: not a notebook": (["exercises", "--out", str(tmp_path / "out"), str(text)],
                                      f"{text}: not a Jupyter notebook"),
        "exercises: --out is a file": (["exercises", "--out", str(text), str(COURSE_FIXTURE)],
                                       f"argument --out: {text} exists and is not a folder"),
    }[case]
    assert message in exits_with_usage_error(course.main, argv, capsys)
