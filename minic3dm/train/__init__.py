"""Training C3DM (Sec. 3.2, App. A, F): one readable loop over the weighted losses of Eq. (19).

``train_c3dm(dataset, teacher, config)`` fits a ``C3DM`` to images, masks and sparse
keypoints, supervised by an NR-SFM teacher (the ``fit_c3dpo`` result): per step it

1. draws a batch of B images (``minic3dm.sampling``: inverse propensity over the teacher's
   azimuth, distinct instances),
2. runs the model (``C3DM.forward``: kappa, basis, alpha, beta, R, closed-form t),
3. computes every loss of non-zero weight (``loss_terms``, ``train/terms.py``) and their total
   (Eq. 19),
4. takes one optimiser step, logs the weighted terms, and checkpoints every so often.

Data. ``dataset`` is any sequence of sample dicts (``data_synth.make_dataset`` or your own
data in the same format) with at least ``image`` (3, H, W) float in [0, 1], ``mask``
(1, H, W) bool, ``keypoints`` (K, 2) pixels, ``keypoint_visibility`` (K,) bool,
``intrinsics`` (3, 3), ``camera`` (model name) and optionally ``instance_id``. The teacher is
aligned with it: ``teacher.alpha[i]``, ``teacher.R[i]`` belong to ``dataset[i]``, and
``teacher.basis`` (D+1, K, 3) is the basis B* at the K keypoints.

Fresh samples. A fixed training set of a few thousand images overfits at CPU scale. When
the data come from a renderer, pass ``fresh_source(n, seed) -> sequence of samples`` and set
``TrainConfig.fresh_pool``: the training pool is then replaced every ``fresh_every`` steps by
``fresh_pool`` newly rendered samples (seeded by the run seed and the refresh count), whose
teacher targets come from ``teacher.predict`` on their keypoints; ``dataset`` is used only to
check the format. ``minic3dm.pools.synthetic_source`` builds such a source from a
``data_synth`` category. The next pool is rendered in a background thread while the current
one trains (``pools.FreshPools``); on a 2-core CPU that hides most of its cost. Runs that
train on the same pools (ablations: same seed, source and teacher) can share them through
a ``pools.PoolCache``.

History. ``model.history`` is a list with one dict per step: the weighted value of each term
(keys of ``losses.TERMS``) and ``"total"``. It is saved in checkpoints, not by ``model.save``.

Several processes. ``parallel`` (a ``minic3dm.distributed.Parallel``) runs the loop as one rank
of a ``torchrun`` job: each rank computes its share of every batch, the model is wrapped in
``DistributedDataParallel``, the ranks agree on the logged losses, the clock and when to stop,
and rank 0 alone writes checkpoints (``minic3dm.distributed`` says exactly what is shared).
Without it (the default) the loop is the single process described above.

Command line: ``python -m minic3dm.train --help`` (``__main__.py`` hands over to
``minic3dm.cli.train``, which imports this loop).

Deviations from the paper: Adam (lr 3e-4, cosine decay) instead of SGD with momentum
(lr 1e-3, divided on plateaus), because a few minutes of CPU training cannot afford SGD's
slow start; ``optimiser="sgd"`` gives App. A's optimiser.
"""
from __future__ import annotations

import math
import os
import time
import warnings
from dataclasses import asdict, dataclass, field
from typing import Callable, Sequence

import torch
from tqdm.auto import tqdm

from minic3dm.checkpoint import (CheckpointError, check_checkpoint_path, check_resume, load_checkpoint, run_identity,
                                 save_checkpoint)
from minic3dm.features import FilterBankFeatures, PhotometricFeatures
from minic3dm.losses import LossWeights, total_loss
from minic3dm.losses.min_k import batch_problem
from minic3dm.model import C3DM, C3DMConfig, CameraSpec
from minic3dm.pools import FreshPools, PoolCache, TrainingPool
from minic3dm.sampling import allowed_pairs, check_samples, collate
from minic3dm.train.terms import loss_terms
from minic3dm.validation import check_device, is_int, is_real


DTYPES = {"float32": torch.float32, "float64": torch.float64}  # TrainConfig.dtype -> torch dtype


@dataclass
class TrainConfig:
    """Training settings (App. A and F values where the paper gives them).

    Attributes:
        batch_size: images per batch. App. A: 10.
        lr: (peak) learning rate. App. A: 1e-3 with SGD. Ours: 3e-4 with Adam: with 1e-3 and
            batches of 10 the rotation head did not learn on cars (``benchmarks/RESULTS.md``,
            "Design choices").
        optimiser: ``"adam"`` (ours, see the module docstring) or ``"sgd"`` (momentum 0.9).
        lr_schedule: ``"cosine"`` (ours: decay from ``lr`` to 0 over the run; the run's
            progress is the larger of ``step / max_steps`` and ``elapsed / max_minutes``) or
            ``"constant"``. App. A divides by 10 on plateaus, which a few minutes never reach.
        max_steps: stop after this many steps in total (counting resumed ones); None: no limit.
        max_minutes: stop after this much wall-clock time in this call; None: no limit.
            At least one of the two limits must be set.
        seed: an int >= 0; seeds the model initialisation, the batch sampler, the sphere
            samples of the mask loss and the fresh pools. Same seed, same numbers.
        weights: loss weights and thresholds (``LossWeights``); a zero weight switches its
            term off. ``weights.k`` is the k of the min-k loss (App. A: 6).
        features: ``"filterbank"`` (the download-free perceptual features) or
            ``"photometric"`` (raw colours) for the appearance losses. The filter bank won
            on faces, raw colours on cars (``benchmarks/RESULTS.md``, "Design choices"); each
            category's recipe picks one (``minic3dm.recipes``).
        inverse_propensity: sample by the inverse azimuth propensity (App. A); False: uniform.
        azimuth_bins: bins of the azimuth histogram. App. A: 16.
        fresh_pool: samples rendered by the ``fresh_source`` per refresh (0: train on
            ``dataset`` as given).
        fresh_every: steps between refreshes of the fresh pool.
        device: where to train (``"cpu"``, ``"cuda"``, ``"cuda:N"``, ``"mps"``); one this
            machine lacks is refused at construction (``validation.check_device``).
        checkpoint_path: where checkpoints go (None: none). If the file exists when training
            starts, training resumes from it, provided it was written by a run with the same
            settings (all fields but the stopping limits, device, checkpointing and progress),
            network sizes and data (``minic3dm.checkpoint.check_resume``). Its folder must exist
            and be writable (checked before the first step).
        checkpoint_every: steps between checkpoints (one is also written at the end).
        resume_may_change: TrainConfig fields a resume may set otherwise than the run that
            wrote the checkpoint, e.g. ``("weights",)`` for a staged schedule that trains the
            geometry terms first and then all of them (notebook 08).
        model: the network sizes; None takes D from the teacher and the image size and
            camera from the data, with the other ``C3DMConfig`` defaults (``default_model_config``).
        progress: show a tqdm progress bar.
        dtype: ``"float32"`` (the default) or ``"float64"``: the precision of the weights, the
            batch and the teacher targets. Double precision costs about twice the time; it is
            there for checks whose tolerance must sit far below float32 rounding (the
            two-process test of ``tests/test_distributed.py``) and for numerical debugging.
    """

    batch_size: int = 10
    lr: float = 3e-4
    optimiser: str = "adam"
    lr_schedule: str = "cosine"
    max_steps: int | None = 1000
    max_minutes: float | None = None
    seed: int = 0
    weights: LossWeights = field(default_factory=LossWeights)
    features: str = "filterbank"
    inverse_propensity: bool = True
    azimuth_bins: int = 16
    fresh_pool: int = 0
    fresh_every: int = 20
    device: str = "cpu"
    checkpoint_path: str | None = None
    checkpoint_every: int = 100
    resume_may_change: tuple[str, ...] = ()
    model: C3DMConfig | None = None
    progress: bool = True
    dtype: str = "float32"

    def __post_init__(self):
        if self.max_steps is None and self.max_minutes is None:
            raise ValueError("max_steps and max_minutes must not both be None (training would not stop)")
        if self.max_steps is not None and not (is_int(self.max_steps) and self.max_steps >= 1):
            raise ValueError(f"max_steps must be None or an int >= 1, got {self.max_steps!r}")
        if self.max_minutes is not None and not (is_real(self.max_minutes) and self.max_minutes > 0):
            raise ValueError(f"max_minutes must be None or a finite number > 0, got {self.max_minutes!r}")
        if not (is_real(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be a finite number > 0, got {self.lr!r}")
        if self.optimiser not in ("adam", "sgd"):
            raise ValueError(f"optimiser must be 'adam' or 'sgd', got {self.optimiser!r}")
        if self.lr_schedule not in ("cosine", "constant"):
            raise ValueError(f"lr_schedule must be 'cosine' or 'constant', got {self.lr_schedule!r}")
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {tuple(DTYPES)}, got {self.dtype!r}")
        if self.features not in ("filterbank", "photometric"):
            raise ValueError(f"features must be 'filterbank' or 'photometric', got {self.features!r}")
        for name in ("batch_size", "fresh_every", "checkpoint_every", "azimuth_bins"):
            if not (is_int(getattr(self, name)) and getattr(self, name) >= 1):
                raise ValueError(f"{name} must be an int >= 1, got {getattr(self, name)!r}")
        for name in ("fresh_pool", "seed"):
            if not (is_int(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be an int >= 0, got {getattr(self, name)!r}")
        for name in ("inverse_propensity", "progress"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if not isinstance(self.weights, LossWeights):
            raise ValueError(f"weights must be a LossWeights, got {type(self.weights).__name__}")
        if self.model is not None and not isinstance(self.model, C3DMConfig):
            raise ValueError(f"model must be None or a C3DMConfig, got {type(self.model).__name__}")
        check_device(self.device, "TrainConfig.device")


# ----------------------------------------------------------------------------- the loop


def default_model_config(sample: dict, D: int, **fields) -> C3DMConfig:
    """The ``C3DMConfig`` that training builds when ``TrainConfig.model`` is None.

    Args:
        sample: one sample dict of the dataset (its image size, camera model and intrinsics).
        D: the teacher's number of basis vectors.
        **fields: other ``C3DMConfig`` fields to set (e.g. ``phi_context=True``).
    """
    return C3DMConfig(D=D, image_size=int(sample["image"].shape[-1]), camera_model=sample["camera"],
                      intrinsics=tuple(map(tuple, sample["intrinsics"].tolist())), **fields)


def _build_model(config: TrainConfig, sample: dict, D: int) -> C3DM:
    model_config = default_model_config(sample, D) if config.model is None else config.model
    if model_config.D != D:
        raise ValueError(f"config.model.D is {model_config.D}, but the teacher has D = {D} basis vectors")
    with torch.random.fork_rng(devices=[]):  # seeded initialisation without touching the global RNG
        torch.manual_seed(config.seed)
        return C3DM(model_config)


def _data_facts(dataset: Sequence[dict], D: int, fresh: bool) -> dict:
    """What a checkpoint records of the data, for ``check_resume`` (None: not known)."""
    meta = getattr(dataset, "meta", None)
    return {"camera": dataset[0]["camera"], "image_size": int(dataset[0]["image"].shape[-1]),
            "keypoints": int(dataset[0]["keypoints"].shape[0]), "basis": D,
            "samples": None if fresh else len(dataset),
            "category": meta.get("category") if isinstance(meta, dict) else None}


def train_c3dm(dataset: Sequence[dict], teacher, config: TrainConfig,
               fresh_source: Callable[[int, int], Sequence[dict]] | None = None, parallel=None,
               pool_cache: PoolCache | None = None) -> C3DM:
    """Trains C3DM on ``dataset`` under ``teacher`` (see the module docstring).

    Args:
        dataset: sequence of N sample dicts.
        teacher: the ``fit_c3dpo`` result on the dataset's keypoints: ``basis`` (D+1, K, 3),
            ``alpha`` (N, D), ``R`` (N, 3, 3), and ``predict`` if ``fresh_source`` is given.
        config: TrainConfig.
        fresh_source: optional ``(n, seed) -> samples`` renderer (``pools.synthetic_source``).
        parallel: None (one process) or the ``minic3dm.distributed.Parallel`` of this rank;
            ``config.batch_size`` is then the batch of all ranks together.
        pool_cache: optional ``pools.PoolCache(fresh_source, teacher)`` shared with other runs
            on the same fresh pools (same seed and ``fresh_pool``): each pool is rendered and
            lifted once, and the numbers are those without it.

    Returns:
        The trained C3DM (on ``config.device``, in train mode) with ``model.history``.
    """
    if not isinstance(config, TrainConfig):
        raise ValueError(f"config must be a TrainConfig (e.g. TrainConfig(max_steps=100), or a recipe's "
                         f"train_config), got {type(config).__name__}")
    missing = [name for name in ("basis", "alpha", "R") if not hasattr(teacher, name)]
    if missing:
        raise ValueError(f"teacher must be a fitted teacher (fit_teacher or Recipe.fit_teacher: basis, alpha, R), "
                         f"got {type(teacher).__name__} without {', '.join(missing)}")
    check_samples(dataset)
    if config.checkpoint_path:
        check_checkpoint_path(config.checkpoint_path)
    camera, dtype = dataset[0]["camera"], DTYPES[config.dtype]
    basis = torch.as_tensor(teacher.basis).detach().to(dtype)
    if basis.dim() != 3 or basis.shape[2] != 3 or basis.shape[1] != dataset[0]["keypoints"].shape[0]:
        raise ValueError(f"teacher.basis must have shape (D+1, K, 3) with K = {dataset[0]['keypoints'].shape[0]} "
                         f"keypoints, got {tuple(basis.shape)}")
    if not torch.isfinite(basis).all():
        raise ValueError("teacher.basis must be finite, got NaN or inf")
    D = basis.shape[0] - 1
    fresh = config.fresh_pool > 0
    if fresh and fresh_source is None:
        raise ValueError("config.fresh_pool > 0 needs a fresh_source (e.g. synthetic_source(category))")
    if pool_cache is not None and not fresh:
        raise ValueError("pool_cache keeps fresh pools: it needs config.fresh_pool > 0 and a fresh_source")
    if not fresh:
        alpha_star, R_star = (torch.as_tensor(v).detach().to(dtype) for v in (teacher.alpha, teacher.R))
        if tuple(alpha_star.shape) != (len(dataset), D) or tuple(R_star.shape) != (len(dataset), 3, 3):
            raise ValueError(f"teacher.alpha and teacher.R must have shapes ({len(dataset)}, {D}) and "
                             f"({len(dataset)}, 3, 3) (one per sample), got {tuple(alpha_star.shape)} and "
                             f"{tuple(R_star.shape)}")
        fitted = getattr(teacher, "fitted", None)
        if fitted is not None and not bool(torch.as_tensor(fitted).all()):
            # A frame the teacher could not fit has no R* to weight it by viewpoint nor to anchor
            # L_pr; it is left out of training rather than trained on a placeholder pose.
            keep = torch.as_tensor(fitted).cpu().nonzero()[:, 0]
            warnings.warn(f"train_c3dm: {len(dataset) - len(keep)} of {len(dataset)} samples have no teacher targets "
                          f"(teacher.fitted is False: too few visible keypoints) and are left out of training",
                          stacklevel=2)
            dataset = [dataset[int(i)] for i in keep]
            alpha_star, R_star = alpha_star[keep], R_star[keep]
        for name, value in (("teacher.alpha", alpha_star), ("teacher.R", R_star)):
            if not torch.isfinite(value).all():
                raise ValueError(f"{name} must be finite for every sample the teacher fitted, got NaN or inf")
    problem = batch_problem(config.batch_size, 1 if parallel is None else parallel.world_size)
    if problem and config.weights.w_percep:
        raise ValueError(f"config.batch_size {problem} (or weights.w_percep = 0)")
    pool_size = config.fresh_pool if fresh else len(dataset)
    if config.batch_size > pool_size:
        raise ValueError(f"config.batch_size is {config.batch_size}, more than the {pool_size} samples it is drawn "
                         f"from ({'config.fresh_pool' if fresh else 'the dataset'}); lower TrainConfig.batch_size")

    device = check_device(config.device, "TrainConfig.device")
    model = _build_model(config, dataset[0], D).to(device, dtype)
    identity = run_identity(config, model.config, _data_facts(dataset, D, fresh))
    params = model.parameters()
    optimiser = (torch.optim.Adam(params, lr=config.lr) if config.optimiser == "adam"
                 else torch.optim.SGD(params, lr=config.lr, momentum=0.9))
    extractor = (FilterBankFeatures() if config.features == "filterbank" else PhotometricFeatures()).to(device, dtype)
    sphere_generator = torch.Generator().manual_seed(config.seed + 1)
    basis_star = basis.permute(1, 2, 0).contiguous().to(device)  # (K, 3, D+1)
    step, refresh = 0, -1

    pool_options = dict(batch_size=config.batch_size, inverse_propensity=config.inverse_propensity,
                        bins=config.azimuth_bins)
    pool, pools = None, None
    if fresh:
        pools = FreshPools(fresh_source, config.fresh_pool, config.seed, teacher, camera, cache=pool_cache,
                           **pool_options)
    else:
        pool = TrainingPool(dataset, alpha_star, R_star, seed=config.seed + 2, **pool_options)
        if config.weights.w_percep and len(set(pool.ids.tolist())) < 2:
            raise ValueError("dataset must hold at least two instances for the min-k perceptual loss")

    def more_pools(refresh: int) -> bool:
        """Whether a pool after number ``refresh`` can still be needed (worth prefetching)."""
        return config.max_steps is None or (refresh + 1) * config.fresh_every < config.max_steps

    writer = parallel is None or parallel.writer  # the process that checkpoints and shows progress

    def checkpoint():
        if config.checkpoint_path and writer:
            save_checkpoint(config.checkpoint_path, {
                "model": {"config": asdict(model.config), "state_dict": model.state_dict()},
                "optimiser": optimiser.state_dict(), "sampler": pool.sampler.state_dict(),
                "sphere_generator": sphere_generator.get_state(), "step": step, "refresh": refresh,
                "history": model.history, "run": identity})

    def progress() -> float:
        """Fraction of the run done: by steps, or by this call's wall-clock budget."""
        done = 0.0 if config.max_steps is None else step / config.max_steps
        if config.max_minutes is not None:
            done = max(done, elapsed() / (60 * config.max_minutes))
        return min(done, 1.0)

    def elapsed() -> float:
        """Seconds this call has trained; under ``parallel`` rank 0's count, so that all ranks agree."""
        seconds = time.monotonic() - start_time
        return seconds if parallel is None else parallel.agree(seconds)

    try:
        if config.checkpoint_path and os.path.exists(config.checkpoint_path):
            state = load_checkpoint(config.checkpoint_path)
            check_resume(config.checkpoint_path, state["run"], identity, config.resume_may_change)
            step, refresh, model.history = state["step"], state["refresh"], state["history"]
            if fresh and refresh >= 0:
                pool = pools.get(refresh, prefetch=more_pools(refresh))
            try:
                model.load_state_dict(state["model"]["state_dict"])
                optimiser.load_state_dict(state["optimiser"])
                sphere_generator.set_state(state["sphere_generator"])
                pool.sampler.load_state_dict(state["sampler"])
            except (RuntimeError, ValueError, KeyError, TypeError) as error:  # a damaged entry of the right run
                raise CheckpointError(f"{config.checkpoint_path}: cannot restore the training state "
                                      f"({type(error).__name__}: {error})") from None

        forward = model if parallel is None else parallel.start(model, step)
        start_time = time.monotonic()
        bar = tqdm(total=config.max_steps, initial=step, disable=not (config.progress and writer), desc="C3DM")
        model.train()
        while config.max_steps is None or step < config.max_steps:
            if config.max_minutes is not None and elapsed() > 60 * config.max_minutes:
                break
            if fresh and step // config.fresh_every != refresh:
                refresh = step // config.fresh_every
                pool = pools.get(refresh, prefetch=more_pools(refresh))
            if config.lr_schedule == "cosine":
                for group in optimiser.param_groups:
                    group["lr"] = config.lr * 0.5 * (1 + math.cos(math.pi * progress()))
            idx = pool.sampler.sample() if parallel is None else parallel.shard(pool.sampler.sample())
            batch = collate(pool.samples, idx, device, dtype)
            out = forward(batch["image"], batch["mask"], CameraSpec(camera, batch["intrinsics"]))
            terms = loss_terms(model, out, batch, pool.alpha_star[idx].to(device, dtype),
                               pool.R_star[idx].to(device, dtype),
                               basis_star, config.weights, extractor, allowed_pairs(pool.ids[idx]).to(device),
                               sphere_generator)
            total, logged = total_loss(terms, config.weights, camera)
            optimiser.zero_grad(set_to_none=True)
            total.backward()
            optimiser.step()
            step += 1
            logged, stop = {**logged, "total": float(total.detach())}, False
            if parallel is not None:
                logged, stop = parallel.after_step(logged)
            model.history.append(logged)
            bar.update(1)
            bar.set_postfix(loss=f"{model.history[-1]['total']:.4f}")
            if step % config.checkpoint_every == 0:
                checkpoint()
            if stop:
                break
    finally:
        if pools is not None:
            pools.close()
    bar.close()
    checkpoint()
    if parallel is not None:
        parallel.wait_for_rank_0()  # every rank returns once the last checkpoint is written
    return model

