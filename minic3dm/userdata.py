"""Your own data on disk: images, masks and 2D keypoints of one category, for ``minic3dm.train``.

C3DM needs, per image, only what a person can annotate: the image, the object's silhouette
and a few 2D keypoints (Sec. 3.2). This module fixes a folder layout for them, loads it into
the sample dicts ``data_synth`` produces (the keys of ``minic3dm.sampling.REQUIRED_KEYS`` plus
``instance_id``), and writes any such dataset back in the same layout.

Layout of a dataset folder ``DIR``::

    DIR/images/<name>.png       RGB (or grey / RGBA, converted to RGB), 8 bit (16-bit PNGs
                                and other formats are refused); all images
                                have one size H = W, a multiple of 16 (64 is what the
                                models are sized for)
    DIR/masks/<name>.png        one per image, same <name>, same size; a pixel is
                                foreground when its grey value is >= 128
    DIR/annotations.npz         numpy arrays, one row per image, rows in the order of the
                                sorted image names:
        keypoints     (N, K, 2) float   pixels (x, y); origin at the image's top-left
                                        corner, pixel centres at (j + 0.5, i + 0.5)
        visibility    (N, K)    bool    annotated and visible; visible keypoints must lie
                                        inside the image (0 <= x < W, 0 <= y < H), the
                                        others may hold any value (NaN loads as 0)
        camera        ()        str     optional: "orthographic" (default) or "perspective"
        intrinsics    (3, 3) or (N, 3, 3) float   [[f_x, s, c_x], [0, f_y, c_y], [0, 0, 1]],
                                        f_x, f_y > 0; optional for orthographic (default
                                        geometry.default_intrinsics: f = H / 3 pixels per
                                        unit, principal point at the centre), required for
                                        perspective (pixels)
        instance_ids  (N,)      int     optional: images of one object instance share an
                                        id (the appearance loss compares other instances
                                        only, and held-out splits keep instances apart);
                                        default: every image its own instance
    DIR/ground_truth.npz        optional, for benchmarking only (``save_user_dataset``
                                writes it for synthetic data): depth (N, 1, H, W) and
                                kappa (N, 3, H, W), the ``data_synth`` ground truth

Reconstruction needs no keypoints (the point of C3DM): ``load_image_folder(IMAGES, MASKS)``
reads just the two folders of PNGs, with the same names, sizes and rules as above.

Pixel and camera conventions are those of ``minic3dm/conventions.md``. Every problem found
while loading raises ``UserDataError`` (a ``ValueError``) naming the file, the image and what
was expected. Images load as float32 in [0, 1], quantised to 8 bit by the PNG format.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from minic3dm.geometry import CAMERA_MODELS, default_intrinsics
from minic3dm.io import create_folder_atomically, read_npz, save_png
from minic3dm.nets import LAST_STRIDE
from minic3dm.sampling import check_samples
from minic3dm.validation import check_camera_intrinsics

ANNOTATIONS = "annotations.npz"
GROUND_TRUTH = "ground_truth.npz"
GROUND_TRUTH_KEYS = {"depth": 1, "kappa": 3}  # key: channels of the (N, C, H, W) array


class UserDataError(ValueError):
    """A dataset folder does not follow the layout of ``minic3dm.userdata`` (or samples given to
    ``save_user_dataset`` cannot be written in it)."""


class UserDataset(torch.utils.data.Dataset):
    """Loaded samples, one dict per image with the keys of ``data_synth`` samples that real
    data can have: ``image`` (3, H, W) float32, ``mask`` (1, H, W) bool, ``keypoints``
    (K, 2) float32, ``keypoint_visibility`` (K,) bool, ``intrinsics`` (3, 3) float32,
    ``camera`` str, ``instance_id`` () int64, and ``depth``, ``kappa`` where
    ``ground_truth.npz`` exists.

    Attributes:
        samples: the list of sample dicts; names: the image names (file stems), same order.
        camera: the camera model of every sample.
    """

    def __init__(self, samples: list[dict], names: list[str]):
        self.samples, self.names = samples, names

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> dict:
        return self.samples[i]

    @property
    def camera(self) -> str:
        return self.samples[0]["camera"]

    def subset(self, indices) -> "UserDataset":
        """A dataset with the samples ``indices`` (ints)."""
        indices = [int(i) for i in indices]
        return UserDataset([self.samples[i] for i in indices], [self.names[i] for i in indices])

    def split(self, test_fraction: float, seed: int = 0) -> tuple["UserDataset", "UserDataset"]:
        """(train, test) by instance: a random ``test_fraction`` of the instances (at least
        one, never all) is held out, so that no instance is in both."""
        if not 0.0 < test_fraction < 1.0:
            raise ValueError(f"test_fraction must be in (0, 1), got {test_fraction!r}")
        ids = np.array([int(s["instance_id"]) for s in self.samples])
        unique = np.unique(ids)
        if len(unique) < 2:
            raise ValueError("split needs at least 2 instances")
        n_test = min(max(1, int(round(test_fraction * len(unique)))), len(unique) - 1)
        test_ids = np.random.default_rng(seed).permutation(unique)[:n_test]
        is_test = np.isin(ids, test_ids)
        return self.subset(np.flatnonzero(~is_test)), self.subset(np.flatnonzero(is_test))


def _read_png(path: Path, mode: str) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            return np.asarray(image.convert(mode))
    except (OSError, UnidentifiedImageError) as error:
        raise UserDataError(f"{path}: not a readable PNG image ({error})") from None


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _check_8_bit_png(path: Path) -> None:
    """Raises UserDataError unless ``path`` is a PNG of at most 8 bits per channel: 16-bit PNGs
    would be read inexactly (Pillow truncates or rescales them), other formats not at all."""
    try:
        with open(path, "rb") as f:
            header = f.read(25)  # signature (8), IHDR length and type (8), width, height (8), bit depth (1)
    except OSError as error:
        raise UserDataError(f"{path}: not a readable file ({error})") from None
    if len(header) < 25 or header[:8] != PNG_SIGNATURE or header[12:16] != b"IHDR":
        raise UserDataError(f"{path}: not a PNG file (only PNG images can be read exactly; convert it to an "
                            f"8-bit PNG)")
    if header[24] > 8:
        raise UserDataError(f"{path}: a {header[24]}-bit PNG; images and masks must have 8 bits per channel "
                            f"(convert it, e.g. with PIL: Image.fromarray((a >> 8).astype('uint8')))")


def _list_pngs(folder: Path) -> list[str]:
    """The sorted stems of ``folder``'s ``.png`` files; UserDataError naming any other file
    (hidden files aside), which would otherwise be skipped without a word."""
    others = sorted(p.name for p in folder.iterdir() if p.suffix != ".png" and not p.name.startswith("."))
    if others:
        raise UserDataError(f"{folder}: holds files that are not .png images: {others[:5]}"
                            + (f" and {len(others) - 5} more" if len(others) > 5 else "")
                            + " (convert them to 8-bit PNG, or move them out)")
    return sorted(p.stem for p in folder.glob("*.png"))


def _read_npz(path: Path) -> dict:
    return read_npz(path, UserDataError, "numpy .npz file (np.savez)")


def _read_ground_truth(path: Path) -> dict:
    truth = _read_npz(path)
    if not set(GROUND_TRUTH_KEYS) & set(truth):
        raise UserDataError(f"{path}: holds none of the arrays {sorted(GROUND_TRUTH_KEYS)} (got {sorted(truth)})")
    return truth


def _check_image_size(H: int, W: int, where) -> None:
    if H != W or H % LAST_STRIDE:
        raise UserDataError(f"{where}: images must be square with a side divisible by {LAST_STRIDE} (e.g. 64 x 64), "
                            f"got {W} x {H}")


def _array(annotations: dict, key: str, shape: tuple, where: str, dtype=None) -> np.ndarray:
    """annotations[key] checked against ``shape`` (None entries are free)."""
    if key not in annotations:
        raise UserDataError(f"{where} has no array {key!r}")
    a = annotations[key]
    if dtype is not None and not (np.issubdtype(a.dtype, np.number) or a.dtype == np.bool_):
        raise UserDataError(f"{where}: {key!r} must be a numeric array, got dtype {a.dtype}")
    if a.ndim != len(shape) or any(s is not None and a.shape[d] != s for d, s in enumerate(shape)):
        expected = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
        raise UserDataError(f"{where}: {key!r} must have shape {expected}, got {a.shape}")
    return a if dtype is None else a.astype(dtype)


def _intrinsics(annotations: dict, camera: str, N: int, H: int, W: int, where: str) -> np.ndarray:
    if "intrinsics" not in annotations:
        if camera == "perspective":
            raise UserDataError(f"{where}: 'intrinsics' (3, 3) or (N, 3, 3) is required for a perspective camera")
        return np.tile(default_intrinsics(H, W).numpy(), (N, 1, 1))
    K = annotations["intrinsics"]
    if not np.issubdtype(K.dtype, np.number):
        raise UserDataError(f"{where}: 'intrinsics' must be a numeric array, got dtype {K.dtype}")
    K = K.astype(np.float32)
    if K.shape == (3, 3):
        K = np.tile(K, (N, 1, 1))
    if K.shape != (N, 3, 3):
        raise UserDataError(f"{where}: 'intrinsics' must have shape (3, 3) or ({N}, 3, 3), got {K.shape}")
    try:
        check_camera_intrinsics(torch.from_numpy(K), "'intrinsics'")
    except ValueError as error:
        raise UserDataError(f"{where}: {error}") from None
    return K


def load_user_dataset(path) -> UserDataset:
    """Loads and validates a dataset folder (layout in the module docstring).

    Args:
        path: the folder ``DIR``.

    Returns:
        a ``UserDataset`` of N sample dicts.

    Raises:
        UserDataError: missing files, files in ``images/`` or ``masks/`` that are not 8-bit
            PNGs, images and masks of other sizes, wrong array shapes, visible keypoints
            outside the image, intrinsics not of the form above, an unknown camera model,
            empty masks.
    """
    root = Path(path)
    if not root.is_dir():
        raise UserDataError(f"{root}: no such dataset folder")
    for sub in ("images", "masks"):
        if not (root / sub).is_dir():
            raise UserDataError(f"{root / sub}: missing folder (see minic3dm.userdata for the layout)")
    if not (root / ANNOTATIONS).is_file():
        raise UserDataError(f"{root / ANNOTATIONS}: missing file (keypoints and visibility)")
    names = _list_pngs(root / "images")
    _list_pngs(root / "masks")
    if not names:
        raise UserDataError(f"{root / 'images'}: no .png images")
    N = len(names)
    where = str(root / ANNOTATIONS)
    annotations = _read_npz(root / ANNOTATIONS)
    kp = _array(annotations, "keypoints", (N, None, 2), where, np.float32)
    K_kp = kp.shape[1]
    vis = _array(annotations, "visibility", (N, K_kp), where)
    if vis.dtype != np.bool_:
        raise UserDataError(f"{where}: 'visibility' must be a bool array, got {vis.dtype}")
    camera = str(annotations["camera"]) if "camera" in annotations else "orthographic"
    if camera not in CAMERA_MODELS:
        raise UserDataError(f"{where}: 'camera' must be one of {CAMERA_MODELS}, got {camera!r}")
    ids = (_array(annotations, "instance_ids", (N,), where) if "instance_ids" in annotations
           else np.arange(N))
    if not np.issubdtype(ids.dtype, np.integer):
        raise UserDataError(f"{where}: 'instance_ids' must be integers, got {ids.dtype}")
    truth = _read_ground_truth(root / GROUND_TRUTH) if (root / GROUND_TRUTH).exists() else {}

    samples, size = [], None
    for n, name in enumerate(names):
        image_path, mask_path = root / "images" / f"{name}.png", root / "masks" / f"{name}.png"
        if not mask_path.is_file():
            raise UserDataError(f"{mask_path}: missing mask for image {image_path.name}")
        _check_8_bit_png(image_path), _check_8_bit_png(mask_path)
        image, mask = _read_png(image_path, "RGB"), _read_png(mask_path, "L") >= 128
        H, W = image.shape[:2]
        if size is None:
            _check_image_size(H, W, image_path)
            size = H
            K = _intrinsics(annotations, camera, N, H, W, where)
        if (H, W) != (size, size):
            raise UserDataError(f"{image_path}: is {W} x {H}, but the first image is {size} x {size}")
        if mask.shape != (H, W):
            raise UserDataError(f"{mask_path}: is {mask.shape[1]} x {mask.shape[0]}, its image is {W} x {H}")
        if not mask.any():
            raise UserDataError(f"{mask_path}: no foreground pixel (grey value >= 128)")
        visible = vis[n]
        x, y = kp[n, :, 0], kp[n, :, 1]
        bad = visible & ~(np.isfinite(x) & np.isfinite(y) & (x >= 0) & (x < W) & (y >= 0) & (y < H))
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            raise UserDataError(f"{where}: visible keypoint {j} of image {name!r} at ({x[j]}, {y[j]}) lies outside "
                                f"the image (0 <= x < {W}, 0 <= y < {H})")
        sample = {
            "image": torch.from_numpy(image.transpose(2, 0, 1).astype(np.float32) / 255.0),
            "mask": torch.from_numpy(mask[None].copy()),
            "keypoints": torch.from_numpy(np.where(np.isfinite(kp[n]), kp[n], 0.0).astype(np.float32)),
            "keypoint_visibility": torch.from_numpy(visible.copy()),
            "intrinsics": torch.from_numpy(K[n].copy()),
            "camera": camera,
            "instance_id": torch.tensor(int(ids[n]), dtype=torch.int64),
        }
        for key, channels in GROUND_TRUTH_KEYS.items():
            if key in truth:
                sample[key] = torch.from_numpy(
                    _array(truth, key, (N, channels, H, W), str(root / GROUND_TRUTH), np.float32)[n].copy())
        samples.append(sample)
    return UserDataset(samples, names)


def load_image_folder(images, masks) -> tuple[list[str], torch.Tensor, torch.Tensor]:
    """The images of folder ``images`` and their masks in folder ``masks`` (same file names).

    Args:
        images, masks: folders of 8-bit PNGs, one mask per image (the rules of ``images/``
            and ``masks/`` in the module docstring; any size, one for all).

    Returns:
        (names: the sorted file stems, images (N, 3, H, W) float32 in [0, 1],
        masks (N, 1, H, W) bool).

    Raises:
        UserDataError: a missing or empty folder, an image without a mask or a mask without
            an image (all named), a file that is not an 8-bit PNG, sizes that differ, an
            empty mask.
    """
    images, masks = Path(images), Path(masks)
    for folder in (images, masks):
        if not folder.is_dir():
            raise UserDataError(f"{folder}: no such folder")
    names, mask_names = _list_pngs(images), _list_pngs(masks)
    if not names:
        raise UserDataError(f"{images}: no .png images")
    without_mask, without_image = sorted(set(names) - set(mask_names)), sorted(set(mask_names) - set(names))
    problems = ([f"images without a mask in {masks}: {without_mask[:5]}"] if without_mask else []) + (
        [f"masks without an image in {images}: {without_image[:5]}"] if without_image else [])
    if problems:
        raise UserDataError("; ".join(problems) + " (each image needs a mask of the same file name)")
    image_list, mask_list, size = [], [], None
    for name in names:
        image_path, mask_path = images / f"{name}.png", masks / f"{name}.png"
        _check_8_bit_png(image_path), _check_8_bit_png(mask_path)
        image, mask = _read_png(image_path, "RGB"), _read_png(mask_path, "L") >= 128
        size = image.shape[:2] if size is None else size
        if image.shape[:2] != size:
            raise UserDataError(f"{image_path}: is {image.shape[1]} x {image.shape[0]}, but {images / names[0]}.png "
                                f"is {size[1]} x {size[0]}")
        if mask.shape != image.shape[:2]:
            raise UserDataError(f"{mask_path}: is {mask.shape[1]} x {mask.shape[0]}, its image is "
                                f"{image.shape[1]} x {image.shape[0]}")
        if not mask.any():
            raise UserDataError(f"{mask_path}: no foreground pixel (grey value >= 128)")
        image_list.append(image.transpose(2, 0, 1))
        mask_list.append(mask[None])
    return (names, torch.from_numpy(np.stack(image_list).astype(np.float32) / 255.0),
            torch.from_numpy(np.stack(mask_list)))


def save_user_dataset(dataset, path, ground_truth: bool = True) -> None:
    """Writes a sequence of sample dicts (``data_synth.make_dataset``, ``UserDataset``) in
    the layout of the module docstring, images named ``000000.png``, ``000001.png``, ...

    The samples are checked before anything is written, and the folder is filled under a
    temporary name and renamed at the end (``minic3dm.io.create_folder_atomically``): a failed
    or killed write leaves no folder at ``path``.

    Args:
        dataset: N >= 1 samples with ``image``, ``mask``, ``keypoints``,
            ``keypoint_visibility``, ``intrinsics``, ``camera`` and optionally
            ``instance_id``, ``depth``, ``kappa``.
        path: the folder to create; it must not exist or be empty.
        ground_truth: also write ``depth`` and ``kappa`` to ``ground_truth.npz`` when every
            sample has them.

    Raises:
        UserDataError: ``path`` is not a new or empty folder, or a sample is not one the
            layout can hold (``minic3dm.sampling.check_samples``, square images of a side
            divisible by 16, (3, 3) intrinsics), named by its index.
    """
    root = Path(path)
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise UserDataError(f"path must be a new or empty folder, {root} exists and is not empty")
    rows = [dataset[n] for n in range(len(dataset))]
    try:
        check_samples(rows, name="dataset")
    except ValueError as error:
        raise UserDataError(f"cannot write {root}: {error}") from None
    _check_image_size(*rows[0]["image"].shape[-2:], f"cannot write {root}: dataset[0]['image']")
    for n, s in enumerate(rows):
        if tuple(np.shape(s["intrinsics"])) != (3, 3):
            raise UserDataError(f"cannot write {root}: dataset[{n}]['intrinsics'] must have shape (3, 3), "
                                f"got {tuple(np.shape(s['intrinsics']))}")
    root.parent.mkdir(parents=True, exist_ok=True)
    create_folder_atomically(root, lambda tmp: _write_folder(tmp, rows, ground_truth))


def _write_folder(root: Path, rows: list[dict], ground_truth: bool) -> None:
    """The files of ``save_user_dataset`` in the existing empty folder ``root``."""
    N = len(rows)
    (root / "images").mkdir()
    (root / "masks").mkdir()
    for n, s in enumerate(rows):
        save_png(root / "images" / f"{n:06d}.png", s["image"].permute(1, 2, 0).clamp(0, 1).numpy())
        save_png(root / "masks" / f"{n:06d}.png", s["mask"][0].numpy().astype(np.uint8) * 255)
    stack = lambda key: np.stack([np.asarray(s[key]) for s in rows])
    annotations = {"keypoints": stack("keypoints").astype(np.float32), "visibility": stack("keypoint_visibility"),
                   "intrinsics": stack("intrinsics").astype(np.float32), "camera": np.array(rows[0]["camera"]),
                   "instance_ids": (stack("instance_id").astype(np.int64) if all("instance_id" in s for s in rows)
                                    else np.arange(N))}
    np.savez(root / ANNOTATIONS, **annotations)
    if ground_truth and all(k in s for s in rows for k in GROUND_TRUTH_KEYS):
        truth = {k: stack(k).astype(np.float32) for k in GROUND_TRUTH_KEYS}
        np.savez_compressed(root / GROUND_TRUTH, **truth)
