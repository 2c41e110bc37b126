"""The held-out protocol (Sec. 4 "Benchmarks", App. E), written once for the demo and every benchmark.

What is held out. Synthetic data: the teacher and C3DM train on
``make_dataset(category, n_train, seed=train_seed + run seed)`` (C3DM also on fresh pools,
seeds from ``pools.FRESH_SEED_BASE`` up) and are scored on the fixed set
``make_dataset(category, n_test, seed=test_seed)`` of other instances (``synthetic_split``).
Your own data: a ``test_fraction`` of the instances, drawn with the run seed (``own_data_split``).

Metrics (each where the data's ground truth allows it; per image, then the mean):

| key | what | needs |
|---|---|---|
| ``d_depth`` | ``d_depth(relative=True)``: mean absolute error after mean/std matching in the mask, in ground-truth depth stds; orthographic cameras take the better of z and -z (the mirror ambiguity), for every method alike | depth |
| ``kappa err`` | ``canonical_map_error`` (degrees) after the orthogonal alignment fitted on the first ``n_align`` training images | kappa |
| ``rot err`` | rotation error (degrees) after the teacher-to-object similarity (``teacher_frame``) | a category, R |
| ``d_pcl`` | ``d_pcl`` of the 360 deg cloud (``c3dm_clouds``, a bank of ``points`` embeddings from the first ``bank_images`` training images) against ``points`` points on the mesh, normalised isotropically (``gt_cloud``), on the first ``pcl_images`` held-out images | meshes |
| ``F@0.2``, ``fscore`` | the F-score of the same aligned clouds at 0.2 and at ``thresholds`` (the paper's Fig. 5) | meshes |
| ``tex err`` | colour error of ``C(kappa; beta)`` on the mask (``texture_errors``) | - |

Rows. ``evaluate`` returns C3DM's row, the baselines a user could compute without ground
truth (``"knows": "user"``: the teacher's keypoint hull, the mean-shape ellipsoid at C3DM's
pose, one mean colour per image; ``user_baselines``), and the oracles, which use the
category's true mean shape (``"knows": "oracle"``: the template at C3DM's pose and at the true
pose; the ground-truth surface resampled, Chamfer's sampling floor). ``table`` prints the
oracles below a labelled line.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from minic3dm.geometry import rotation_angle
from minic3dm.teacher import lift
from minic3dm.validation import check_int

from .alignment import ICPSettings, align_for_pcl
from .baselines import c3dm_clouds, c3dm_predictions, gt_cloud, mean_shape_depth, teacher_frame, template_points
from .canonical import canonical_map_error, fit_kappa_alignment
from .depth import d_depth
from .pointclouds import chamfer, fscore_curve
from .texture import mean_colour_errors, texture_errors
from .user_baselines import ellipsoid_depth, ellipsoid_points, keypoint_hull_clouds, keypoint_hull_depth

C3DM = "C3DM"
RIGID = "rigid C3DM (D = 0)"
HULL = "teacher keypoints, convex hull"
ELLIPSOID = "teacher mean-shape ellipsoid @ C3DM pose"
MEAN_COLOUR = "one mean colour per image"
TEMPLATE_PRED = "template @ C3DM pose"
TEMPLATE_TRUE = "template @ true pose"
GT_RESAMPLED = "ground-truth surface, resampled"
ORACLE_LINE = "*oracles: below this line, the rows use the true mean shape, which a user does not have*"

F_AT = 0.2
"""The F-score threshold of the ``F@0.2`` column (ground-truth units)."""
METRICS = ("d_depth", "d_pcl", "F@0.2", "kappa err", "rot err", "tex err")
"""The columns of ``table``, in order; ``fscore`` (the curve) is kept in the rows for figures."""


@dataclass(frozen=True)
class Protocol:
    """The held-out protocol's settings.

    Attributes:
        train_seed: training sets are ``make_dataset(..., seed=train_seed + run seed)``.
        test_seed: the held-out set's seed (its instances differ from every training set's).
        n_test: held-out images of synthetic data.
        test_fraction: the share of your own data's instances held out.
        n_align: training images the kappa alignment is fitted on.
        bank_images / points: training images the kappa bank is drawn from; points per cloud
            (prediction and ground truth) for d_pcl.
        pcl_images: held-out images scored by d_pcl (the first ones; ICP is the slow part).
        n_init / icp: ICP starts and settings of ``d_pcl``.
        thresholds: F-score thresholds (ground-truth units), ``F_AT`` among them.
        template_seed / resample_seed: template and resampled clouds of image i use these + i,
            never the ground truth's seed i.
        batch: images per forward pass.
    """

    train_seed: int = 1000
    test_seed: int = 7
    n_test: int = 200
    test_fraction: float = 0.2
    n_align: int = 200
    bank_images: int = 50
    points: int = 2000
    pcl_images: int = 10
    n_init: int = 48
    icp: ICPSettings = field(default_factory=ICPSettings)
    thresholds: tuple = tuple(np.round(np.linspace(0.02, 1.0, 50), 4))
    template_seed: int = 20_000
    resample_seed: int = 10_000
    batch: int = 50

    def __post_init__(self):
        for name in ("n_test", "n_align", "bank_images", "points", "n_init", "batch"):
            check_int(getattr(self, name), f"Protocol.{name}", 1)
        check_int(self.pcl_images, "Protocol.pcl_images", 0)
        if not 0.0 < self.test_fraction < 1.0:
            raise ValueError(f"Protocol.test_fraction must be in (0, 1), got {self.test_fraction!r}")
        if F_AT not in self.thresholds:
            raise ValueError(f"Protocol.thresholds must include {F_AT} (the F@{F_AT} column)")


PROTOCOL = Protocol()
"""The protocol every number of ``benchmarks/RESULTS.md`` and the demo's table is measured with."""


def synthetic_split(category, n_train: int, seed: int, image_size: int = 64, protocol: Protocol = PROTOCOL,
                    progress: bool = False):
    """(train, test) ``SyntheticDataset``s of a ``data_synth`` category (see the module).

    Args:
        category: name or ``Category``; n_train: training images; seed: the run seed (>= 0).
        image_size: H = W; protocol: gives the seeds and ``n_test``; progress: tqdm bars.
    """
    from data_synth import make_dataset

    train = make_dataset(category, n_train, seed=protocol.train_seed + seed, image_size=image_size, progress=progress)
    test = make_dataset(category, protocol.n_test, seed=protocol.test_seed, image_size=image_size, progress=progress)
    return train, test


def own_data_split(dataset, seed: int, protocol: Protocol = PROTOCOL):
    """(train, test) of your own dataset (``userdata.load_user_dataset``), split by instance."""
    return dataset.split(protocol.test_fraction, seed=seed)


@dataclass
class HeldOut:
    """What an evaluation reads: the held-out images and what they are scored against.

    Attributes:
        train: training samples (sequence of sample dicts or a ``SyntheticDataset``): the
            kappa alignment and the kappa bank are drawn from their first images.
        test: the held-out samples.
        teacher: the fitted teacher (its frame places the template; it lifts the keypoints).
        category: the ``data_synth`` category, or None for your own data (no template).
        protocol: the ``Protocol``.
    """

    train: Sequence[dict]
    test: Sequence[dict]
    teacher: object
    category: object = None
    protocol: Protocol = PROTOCOL

    def has(self, key: str, split: str = "test") -> bool:
        samples = self.test if split == "test" else self.train
        return key in samples[0]

    def stack(self, key: str, split: str = "test", n: int | None = None) -> torch.Tensor:
        """(N, ...) tensor of ``sample[key]`` over the first n samples (all for None)."""
        samples = self.test if split == "test" else self.train
        n = len(samples) if n is None else min(n, len(samples))
        arrays = getattr(samples, "arrays", None)
        if arrays is not None and key in arrays:
            return torch.from_numpy(arrays[key][:n])
        return torch.stack([torch.as_tensor(samples[i][key]) for i in range(n)])

    @property
    def camera(self) -> str:
        return self.test[0]["camera"]

    def depth_error(self, depth: torch.Tensor) -> float:
        return float(d_depth(depth, self.stack("depth"), self.stack("mask"), flip=self.camera == "orthographic",
                             relative=True).mean())

    def gt_clouds(self) -> list[np.ndarray]:
        p = self.protocol
        return [gt_cloud(self.test[i]["mesh_vertices"], self.test[i]["mesh_faces"], p.points, seed=i)
                for i in range(min(p.pcl_images, len(self.test)))]


def cloud_scores(clouds, gts: list[np.ndarray], protocol: Protocol = PROTOCOL) -> dict:
    """``d_pcl``, ``F@0.2`` and the F-score curve ``fscore`` (list) of clouds against ``gts``,
    one ICP alignment per cloud (``align_for_pcl``), means over the clouds."""
    d, curves = [], []
    for pred, gt in zip(clouds, gts):
        aligned = align_for_pcl(np.asarray(pred, dtype=np.float64), gt, n_init=protocol.n_init, icp=protocol.icp)
        d.append(chamfer(aligned, gt))
        curves.append(fscore_curve(aligned, gt, np.asarray(protocol.thresholds)))
    curve = np.mean(curves, axis=0)
    return {"d_pcl": float(np.mean(d)), f"F@{F_AT}": float(curve[protocol.thresholds.index(F_AT)]),
            "fscore": [float(v) for v in curve]}


def model_outputs(model, held: HeldOut) -> dict:
    """A model's predictions on the held-out images (``c3dm_predictions``: ``depth``, ``kappa``,
    ``R``, ``t``, ``alpha``, ``beta``, ``points``) and ``Q``, the (3, 3) kappa alignment fitted on
    the training images (None without ground-truth kappa)."""
    p = held.protocol
    out = c3dm_predictions(model, held.stack("image"), held.stack("mask"), batch=p.batch,
                           intrinsics=held.stack("intrinsics"))
    out["Q"] = None
    if held.has("kappa", "train"):
        n = p.n_align
        on_train = c3dm_predictions(model, held.stack("image", "train", n), held.stack("mask", "train", n),
                                    batch=p.batch, intrinsics=held.stack("intrinsics", "train", n))
        out["Q"] = fit_kappa_alignment(on_train["kappa"], held.stack("kappa", "train", n),
                                       held.stack("mask", "train", n))
    return out


def rotation_errors(R: torch.Tensor, held: HeldOut) -> torch.Tensor:
    """Per-image rotation error (degrees) of predicted rotations R (N, 3, 3) of the held-out images,
    after the teacher-to-object similarity (``teacher_frame``); needs the category and the true R."""
    frame = teacher_frame(held.category, held.teacher)
    Z = torch.diag(torch.tensor([1.0, 1.0, float(torch.linalg.det(frame.M).sign())]))  # orthographic mirror
    return torch.rad2deg(rotation_angle(R @ frame.M, Z @ held.stack("R")))  # (N,)


def score_model(model, held: HeldOut, name: str = C3DM, outputs: dict | None = None) -> dict:
    """The row of one trained model: every metric of the module table that the data allows.

    Args:
        model: a trained ``C3DM``; held: the ``HeldOut`` set; name: the row's ``method``.
        outputs: ``model_outputs(model, held)`` if already computed.
    """
    p, out = held.protocol, outputs or model_outputs(model, held)
    row = {"method": name, "knows": "user"}
    mask = held.stack("mask")
    if held.has("depth"):
        row["d_depth"] = held.depth_error(out["depth"])
    if out["Q"] is not None and held.has("kappa"):
        row["kappa err"] = canonical_map_error(out["kappa"], held.stack("kappa"), mask, alignment=out["Q"])
    if held.category is not None and held.has("R"):
        row["rot err"] = float(rotation_errors(out["R"], held).mean())
    if held.has("mesh_vertices") and p.pcl_images:
        n = min(p.pcl_images, len(held.test))
        device = next(model.parameters()).device
        bank = model.kappa_bank(held.stack("image", "train", p.bank_images).to(device),
                                held.stack("mask", "train", p.bank_images).to(device), p.points,
                                torch.Generator().manual_seed(0))
        clouds = c3dm_clouds(model, held.stack("image", n=n), held.stack("mask", n=n), bank, batch=p.batch,
                             intrinsics=held.stack("intrinsics", n=n))
        row.update(cloud_scores(clouds, held.gt_clouds(), p))
    row["tex err"] = float(texture_errors(model, held.stack("image"), mask, p.batch).mean())
    return row


def score_baselines(held: HeldOut, outputs: dict, lifted=None) -> list[dict]:
    """The baselines' rows (user-available first, then the oracles), scored like ``score_model``.

    Args:
        held: the ``HeldOut`` set.
        outputs: C3DM's ``model_outputs`` (the ellipsoid and a template are posed by its R, t).
        lifted: ``teacher.lift(held.teacher, held.test)`` if already computed.
    """
    p, test = held.protocol, held.test
    mask, K, camera = held.stack("mask"), held.stack("intrinsics"), held.camera
    basis = held.teacher.basis
    hull = {"method": HULL, "knows": "user"}
    ellipsoid = {"method": ELLIPSOID, "knows": "user"}
    colour = {"method": MEAN_COLOUR, "knows": "user"}
    rows = [hull, ellipsoid, colour]
    clouds = held.has("mesh_vertices") and p.pcl_images > 0
    gts, n = (held.gt_clouds(), min(p.pcl_images, len(test))) if clouds else (None, 0)
    if lifted is None and (clouds or held.has("depth")):
        lifted = lift(held.teacher, test)
    if held.has("depth"):
        hull["d_depth"] = held.depth_error(keypoint_hull_depth(lifted, K, camera, mask))
        ellipsoid["d_depth"] = held.depth_error(ellipsoid_depth(basis, outputs["R"], outputs["t"], K, camera, mask))
    if clouds:
        hull.update(cloud_scores(keypoint_hull_clouds(lifted, p.points, seed=p.template_seed)[:n], gts, p))
        ellipsoid.update(cloud_scores([ellipsoid_points(basis, p.points, p.template_seed + i) for i in range(n)],
                                      gts, p))
    colour["tex err"] = float(mean_colour_errors(held.stack("image"), mask).mean())
    if held.category is None or not held.has("depth"):
        return rows
    cat = held.category
    template_pred = {"method": TEMPLATE_PRED, "knows": "oracle", "d_depth": held.depth_error(mean_shape_depth(
        cat, outputs["R"], outputs["t"], K, camera, mask, frame=teacher_frame(cat, held.teacher)))}
    template_true = {"method": TEMPLATE_TRUE, "knows": "oracle", "d_depth": held.depth_error(mean_shape_depth(
        cat, held.stack("R"), held.stack("t"), K, camera, mask))}
    rows += [template_pred, template_true]
    if clouds:
        template = cloud_scores([template_points(cat, p.points, seed=p.template_seed + i) for i in range(n)], gts, p)
        template_pred.update(template)  # d_pcl is pose-free: one cloud serves both template rows
        template_true.update(template)
        rows.append({"method": GT_RESAMPLED, "knows": "oracle", **cloud_scores(
            [gt_cloud(test[i]["mesh_vertices"], test[i]["mesh_faces"], p.points, seed=p.resample_seed + i)
             for i in range(n)], gts, p)})
    return rows


def evaluate(model, held: HeldOut, others: dict | None = None) -> tuple[list[dict], dict]:
    """Every row of the protocol: C3DM, other trained models (e.g. ``{RIGID: rigid_model}``),
    the user-available baselines, then the oracles.

    Args:
        model: the trained ``C3DM``; held: the ``HeldOut`` set; others: {row name: C3DM}.

    Returns:
        (rows, outputs): the rows (dicts with ``method``, ``knows`` and the metrics) and C3DM's
        ``model_outputs`` (for figures).
    """
    outputs = model_outputs(model, held)
    rows = [score_model(model, held, C3DM, outputs)]
    rows += [score_model(m, held, name) for name, m in (others or {}).items()]
    return rows + score_baselines(held, outputs), outputs


def mean_over_seeds(runs: Sequence[list[dict]]) -> list[dict]:
    """The rows of several runs (one ``evaluate`` per seed) merged by method, in first-seen order.

    Args:
        runs: one list of rows per seed.

    Returns:
        rows with ``method``, ``knows``, ``seeds`` (how many runs had the row), each metric of
        ``METRICS`` as (mean, sd) over the runs that have it (sd with ddof 1; 0 for one run),
        and ``fscore`` as the mean curve.
    """
    merged: dict[str, list[dict]] = {}
    for rows in runs:
        for row in rows:
            merged.setdefault(row["method"], []).append(row)
    out = []
    for method, rows in merged.items():
        row = {"method": method, "knows": rows[0].get("knows", "user"), "seeds": len(rows)}
        for key in METRICS:
            values = [r[key] for r in rows if r.get(key) is not None]
            if values:
                row[key] = (float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else 0.0)
        curves = [r["fscore"] for r in rows if "fscore" in r]
        if curves:
            row["fscore"] = [float(v) for v in np.mean(curves, axis=0)]
        out.append(row)
    return out


def format_value(value, column: str) -> str:
    """A table cell: "-" for None, a float, or a (mean, sd) tuple; degrees with 1 digit, the rest 3."""
    digits = 1 if column in ("kappa err", "rot err") else 3
    if value is None:
        return "-"
    if isinstance(value, tuple):  # (mean, sd) over seeds
        return f"{value[0]:.{digits}f} ± {value[1]:.{digits}f}"
    return f"{value:.{digits}f}"


def table(rows: list[dict], columns: Sequence[str] | None = None, headers: dict | None = None) -> str:
    """The rows as a markdown table: user-available rows first, then a labelled line, then the oracles.
    Rows with no value in any of the columns are left out.

    Args:
        rows: dicts with ``method``, ``knows`` and metric values (floats, or (mean, sd) tuples).
        columns: the metric keys to show (None: those of ``METRICS`` any row has).
        headers: optional {column: header text}.
    """
    columns = [c for c in METRICS if any(c in r for r in rows)] if columns is None else list(columns)
    headers = {**{c: c + (" (deg)" if c in ("kappa err", "rot err") else "") for c in columns}, **(headers or {})}
    lines = ["| method | " + " | ".join(headers[c] for c in columns) + " |", "|---|" + "---:|" * len(columns)]
    rows = [r for r in rows if any(r.get(c) is not None for c in columns)]  # e.g. a colour-only row
    users = [r for r in rows if r.get("knows", "user") == "user"]
    oracles = [r for r in rows if r.get("knows", "user") != "user"]
    for r in users:
        lines.append(f"| {r['method']} | " + " | ".join(format_value(r.get(c), c) for c in columns) + " |")
    if oracles:
        lines.append(f"| {ORACLE_LINE} |" + " |" * len(columns))
        for r in oracles:
            lines.append(f"| oracle: {r['method']} | " + " | ".join(format_value(r.get(c), c) for c in columns) + " |")
    return "\n".join(lines)
