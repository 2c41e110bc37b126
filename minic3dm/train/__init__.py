"""Training C3DM (Sec. 3.2, App. A, F): one readable loop over the weighted losses of Eq. (19).

``train_c3dm(dataset, teacher, config)`` fits a ``C3DM`` to images, masks and sparse
keypoints, supervised by an NR-SFM teacher (the ``fit_c3dpo`` result): per step it

1. draws a batch of B images (``minic3dm.sampling``: inverse propensity over the teacher's
   azimuth, distinct instances),
2. runs the model (``C3DM.forward``: kappa, basis, alpha, beta, R, closed-form t),
3. computes every loss of non-zero weight (``step_terms``, ``train/terms.py``) and their total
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

The loop. ``fit_c3dm`` is the loop and returns a ``TrainResult``: the model and its log (one dict
per step: the weighted value of each term, keys of ``losses.TERMS``, and ``"total"``), which
checkpoints save and ``model.save`` does not. ``train_c3dm`` returns the model alone, the log as
``model.history`` (the course's form). Per step: the pool of the step (``_Pools``), the
learning rate (``lr_at``), a batch with its teacher targets (``TrainingPool.batch``), the forward
pass, ``step_terms``, ``total_loss``, one optimiser step; ``_Run`` holds what a checkpoint saves.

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
from minic3dm.sampling import check_samples
from minic3dm.train.terms import loss_terms, step_terms
from minic3dm.validation import check_device, check_int, is_real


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
        check_int(self.max_steps, "max_steps", 1, optional=True)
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
            check_int(getattr(self, name), name, 1)
        for name in ("fresh_pool", "seed"):
            check_int(getattr(self, name), name, 0)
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


def lr_at(config: TrainConfig, step: int, seconds: float = 0.0) -> float:
    """The learning rate of step ``step`` (0-based), ``seconds`` into this call's training.

    ``"cosine"``: ``lr * (1 + cos(pi * p)) / 2``, where the run's progress p is the larger of
    ``step / max_steps`` and ``seconds / (60 max_minutes)`` (at most 1); ``"constant"``: ``lr``.
    """
    if config.lr_schedule == "constant":
        return config.lr
    done = 0.0 if config.max_steps is None else step / config.max_steps
    if config.max_minutes is not None:
        done = max(done, seconds / (60 * config.max_minutes))
    return config.lr * 0.5 * (1 + math.cos(math.pi * min(done, 1.0)))


def _check_teacher(dataset: Sequence[dict], teacher, dtype: torch.dtype, fresh: bool):
    """The teacher's B* (D+1, K, 3) and, on a fixed dataset, its targets alpha* (N', D) and
    R* (N', 3, 3) with the N' samples it fitted (a frame the teacher could not fit has no R*
    to weight it by viewpoint nor to anchor L_pr: it is left out, with a warning).

    Returns:
        (basis, dataset, alpha_star, R_star); on fresh pools the last two are None.
    """
    missing = [name for name in ("basis", "alpha", "R") if not hasattr(teacher, name)]
    if missing:
        raise ValueError(f"teacher must be a fitted teacher (fit_teacher or Recipe.fit_teacher: basis, alpha, R), "
                         f"got {type(teacher).__name__} without {', '.join(missing)}")
    K = dataset[0]["keypoints"].shape[0]
    basis = torch.as_tensor(teacher.basis).detach().to(dtype)
    if basis.dim() != 3 or basis.shape[2] != 3 or basis.shape[1] != K:
        raise ValueError(f"teacher.basis must have shape (D+1, K, 3) with K = {K} keypoints, got {tuple(basis.shape)}")
    if not torch.isfinite(basis).all():
        raise ValueError("teacher.basis must be finite, got NaN or inf")
    if fresh:
        return basis, dataset, None, None
    N, D = len(dataset), basis.shape[0] - 1
    alpha_star, R_star = (torch.as_tensor(v).detach().to(dtype) for v in (teacher.alpha, teacher.R))
    if tuple(alpha_star.shape) != (N, D) or tuple(R_star.shape) != (N, 3, 3):
        raise ValueError(f"teacher.alpha and teacher.R must have shapes ({N}, {D}) and ({N}, 3, 3) (one per "
                         f"sample), got {tuple(alpha_star.shape)} and {tuple(R_star.shape)}")
    fitted = getattr(teacher, "fitted", None)
    if fitted is not None and not bool(torch.as_tensor(fitted).all()):
        keep = torch.as_tensor(fitted).cpu().nonzero()[:, 0]
        warnings.warn(f"train_c3dm: {N - len(keep)} of {N} samples have no teacher targets (teacher.fitted is "
                      f"False: too few visible keypoints) and are left out of training", stacklevel=3)
        dataset = [dataset[int(i)] for i in keep]
        alpha_star, R_star = alpha_star[keep], R_star[keep]
    for name, value in (("teacher.alpha", alpha_star), ("teacher.R", R_star)):
        if not torch.isfinite(value).all():
            raise ValueError(f"{name} must be finite for every sample the teacher fitted, got NaN or inf")
    return basis, dataset, alpha_star, R_star


def _check_batch(config: TrainConfig, pool_size: int, fresh: bool, world_size: int) -> None:
    """The batch fits the pool it is drawn from and, with the min-k loss on, its rule (``batch_problem``)."""
    problem = batch_problem(config.batch_size, world_size)
    if problem and config.weights.w_percep:
        raise ValueError(f"config.batch_size {problem} (or weights.w_percep = 0)")
    if config.batch_size > pool_size:
        raise ValueError(f"config.batch_size is {config.batch_size}, more than the {pool_size} samples it is drawn "
                         f"from ({'config.fresh_pool' if fresh else 'the dataset'}); lower TrainConfig.batch_size")


class _Pools:
    """The pool each step draws from: the dataset's, or fresh pool number ``step // fresh_every``
    (``FreshPools``, the next one prefetched while it can still be needed); ``refresh`` is the
    number of the fresh pool in use (-1 before the first)."""

    def __init__(self, config: TrainConfig, dataset, alpha_star, R_star, fresh_source, teacher, camera: str,
                 cache: PoolCache | None):
        self.config, self.refresh, self.fresh, self.pool = config, -1, None, None
        options = dict(batch_size=config.batch_size, inverse_propensity=config.inverse_propensity,
                       bins=config.azimuth_bins)
        if config.fresh_pool > 0:
            self.fresh = FreshPools(fresh_source, config.fresh_pool, config.seed, teacher, camera, cache=cache,
                                    **options)
        else:
            self.pool = TrainingPool(dataset, alpha_star, R_star, seed=config.seed + 2, **options)
            if config.weights.w_percep and len(set(self.pool.ids.tolist())) < 2:
                raise ValueError("dataset must hold at least two instances for the min-k perceptual loss")

    def at(self, step: int) -> TrainingPool:
        if self.fresh is not None and step // self.config.fresh_every != self.refresh:
            self.restore(step // self.config.fresh_every)
        return self.pool

    def restore(self, refresh: int) -> None:
        """Makes fresh pool number ``refresh`` the current one (a resumed run's: nothing for -1)."""
        if self.fresh is not None and refresh >= 0:
            more = self.config.max_steps is None or (refresh + 1) * self.config.fresh_every < self.config.max_steps
            self.refresh, self.pool = refresh, self.fresh.get(refresh, prefetch=more)

    def close(self) -> None:
        if self.fresh is not None:
            self.fresh.close()


class _Run:
    """What a checkpoint holds besides the settings: the step count, the log, the weights, the
    optimiser, the sampler and the sphere samples' generator; rank 0 alone writes it."""

    def __init__(self, config: TrainConfig, parallel, model: C3DM, optimiser, sphere_generator, pools: _Pools,
                 identity: dict):
        self.config, self.model, self.optimiser, self.sphere_generator = config, model, optimiser, sphere_generator
        self.pools, self.identity, self.step, self.history = pools, identity, 0, []
        self.writer = parallel is None or parallel.writer  # the process that checkpoints and shows progress

    def checkpoint(self) -> None:
        if self.config.checkpoint_path and self.writer:
            save_checkpoint(self.config.checkpoint_path, {
                "model": {"config": asdict(self.model.config), "state_dict": self.model.state_dict()},
                "optimiser": self.optimiser.state_dict(), "sampler": self.pools.pool.sampler.state_dict(),
                "sphere_generator": self.sphere_generator.get_state(), "step": self.step,
                "refresh": self.pools.refresh, "history": self.history, "run": self.identity})

    def resume(self) -> None:
        """Restores the state of ``config.checkpoint_path`` if that file exists (``check_resume``)."""
        path = self.config.checkpoint_path
        if not (path and os.path.exists(path)):
            return
        state = load_checkpoint(path)
        check_resume(path, state["run"], self.identity, self.config.resume_may_change)
        self.step, self.history = state["step"], state["history"]
        self.pools.restore(state["refresh"])
        try:
            self.model.load_state_dict(state["model"]["state_dict"])
            self.optimiser.load_state_dict(state["optimiser"])
            self.sphere_generator.set_state(state["sphere_generator"])
            self.pools.pool.sampler.load_state_dict(state["sampler"])
        except (RuntimeError, ValueError, KeyError, TypeError) as error:  # a damaged entry of the right run
            raise CheckpointError(f"{path}: cannot restore the training state "
                                  f"({type(error).__name__}: {error})") from None


def _elapsed(start_time: float, parallel) -> float:
    """Seconds this call has trained; under ``parallel`` rank 0's count, so that all ranks agree."""
    seconds = time.monotonic() - start_time
    return seconds if parallel is None else parallel.agree(seconds)


@dataclass
class TrainResult:
    """What a training call returns (``fit_c3dm``).

    Attributes:
        model: the trained C3DM (on ``config.device``, in train mode).
        history: one dict per step of the run, resumed steps included: the weighted value of
            each term (keys of ``losses.TERMS``) and ``"total"``.
        stopped: the run ended early, on a stop request (``Parallel.request_stop``).
    """

    model: C3DM
    history: list[dict[str, float]]
    stopped: bool = False

    @property
    def steps(self) -> int:
        """The run's step count (resumed steps included)."""
        return len(self.history)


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
        The trained C3DM (on ``config.device``, in train mode), its log as ``model.history``
        (``fit_c3dm`` returns the two side by side, in a ``TrainResult``).
    """
    result = fit_c3dm(dataset, teacher, config, fresh_source, parallel, pool_cache)
    result.model.history = result.history
    return result.model


def fit_c3dm(dataset: Sequence[dict], teacher, config: TrainConfig,
             fresh_source: Callable[[int, int], Sequence[dict]] | None = None, parallel=None,
             pool_cache: PoolCache | None = None) -> TrainResult:
    """The training loop of ``train_c3dm`` (same arguments), returning the model and its log."""
    if not isinstance(config, TrainConfig):
        raise ValueError(f"config must be a TrainConfig (e.g. TrainConfig(max_steps=100), or a recipe's "
                         f"train_config), got {type(config).__name__}")
    check_samples(dataset)
    if config.checkpoint_path:
        check_checkpoint_path(config.checkpoint_path)
    fresh, camera, dtype = config.fresh_pool > 0, dataset[0]["camera"], DTYPES[config.dtype]
    if fresh and fresh_source is None:
        raise ValueError("config.fresh_pool > 0 needs a fresh_source (e.g. synthetic_source(category))")
    if pool_cache is not None and not fresh:
        raise ValueError("pool_cache keeps fresh pools: it needs config.fresh_pool > 0 and a fresh_source")
    basis, dataset, alpha_star, R_star = _check_teacher(dataset, teacher, dtype, fresh)
    D = basis.shape[0] - 1
    world_size = 1 if parallel is None else parallel.world_size
    _check_batch(config, config.fresh_pool if fresh else len(dataset), fresh, world_size)

    device = check_device(config.device, "TrainConfig.device")
    model = _build_model(config, dataset[0], D).to(device, dtype)
    params = model.parameters()
    optimiser = (torch.optim.Adam(params, lr=config.lr) if config.optimiser == "adam"
                 else torch.optim.SGD(params, lr=config.lr, momentum=0.9))
    extractor = (FilterBankFeatures() if config.features == "filterbank" else PhotometricFeatures()).to(device, dtype)
    sphere_generator = torch.Generator().manual_seed(config.seed + 1)
    basis_star = basis.permute(1, 2, 0).contiguous().to(device)  # (K, 3, D+1)
    pools = _Pools(config, dataset, alpha_star, R_star, fresh_source, teacher, camera, pool_cache)
    run = _Run(config, parallel, model, optimiser, sphere_generator, pools,
               run_identity(config, model.config, _data_facts(dataset, D, fresh)))
    try:
        run.resume()
        forward = model if parallel is None else parallel.start(model, run.step)
        start_time, stop = time.monotonic(), False
        bar = tqdm(total=config.max_steps, initial=run.step, disable=not (config.progress and run.writer), desc="C3DM")
        model.train()
        while not stop and (config.max_steps is None or run.step < config.max_steps):
            seconds = 0.0 if config.max_minutes is None else _elapsed(start_time, parallel)
            if config.max_minutes is not None and seconds > 60 * config.max_minutes:
                break
            pool = pools.at(run.step)
            for group in optimiser.param_groups:
                group["lr"] = lr_at(config, run.step, seconds)
            idx = pool.sampler.sample() if parallel is None else parallel.shard(pool.sampler.sample())
            batch = pool.batch(idx, device, dtype)  # with alpha*, R* and the min-k pairs
            out = forward(batch["image"], batch["mask"], CameraSpec(camera, batch["intrinsics"]))
            terms = step_terms(model, out, batch, basis_star, config.weights, extractor, sphere_generator)
            total, logged = total_loss(terms, config.weights, camera)
            optimiser.zero_grad(set_to_none=True)
            total.backward()
            optimiser.step()
            run.step += 1
            logged = {**logged, "total": float(total.detach())}
            if parallel is not None:
                logged, stop = parallel.after_step(logged)  # the ranks' mean, and whether to stop
            run.history.append(logged)
            bar.update(1)
            bar.set_postfix(loss=f"{logged['total']:.4f}")
            if run.step % config.checkpoint_every == 0:
                run.checkpoint()
    finally:
        pools.close()
    bar.close()
    run.checkpoint()
    if parallel is not None:
        parallel.wait_for_rank_0()  # every rank returns once the last checkpoint is written
    return TrainResult(model, run.history, stopped=stop)
