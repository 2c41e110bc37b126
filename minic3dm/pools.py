"""Training pools: the samples a run draws its batches from, with their teacher targets.

Training draws its batches from a ``TrainingPool``: samples (a sequence of sample
dicts), their teacher targets ``alpha*``, ``R*`` and a ``BatchSampler`` over them. The pool is
either the training set with the teacher's own fit, or (``fresh_pool``) samples newly rendered
by a ``fresh_source`` with targets from ``teacher.lift`` (``teacher.predict`` on their keypoints).
``FreshPools`` serves the numbered fresh pools of a run and renders the next one in a
background thread while the current one trains, since rendering and lifting are a sizeable
share of a step (``benchmarks/RESULTS.md``, "Design choices"). A ``PoolCache`` keeps the lifted
pools for the next run that trains on the same ones (a benchmark's ablations), so that each pool
is rendered and lifted once.
"""
from __future__ import annotations

import threading
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable, Sequence

import torch

from minic3dm.sampling import BatchSampler, check_samples, collate, instance_ids, inverse_propensity_weights
from minic3dm.teacher import lift
from minic3dm.validation import check_int

FRESH_SEED_BASE = 10**9
"""Fresh pools are rendered with seeds from here up (``fresh_seed``); keep held-out sets
below it so that they never coincide with a training pool."""


def synthetic_source(category, image_size: int = 64, **options) -> Callable[[int, int], Sequence[dict]]:
    """A ``fresh_source`` rendering new samples of a ``data_synth`` category (name or Category).

    ``source(n, seed)`` returns ``data_synth.make_dataset(category, n, seed, image_size,
    **options)``: n new instances, one image each.
    """
    from data_synth import make_dataset  # the synthetic world is needed only by this source

    def source(n: int, seed: int) -> Sequence[dict]:
        return make_dataset(category, n, seed, image_size=image_size, progress=False, **options)

    return source


class TrainingPool:
    """The samples being trained on, their teacher targets, and a ``BatchSampler`` over them.

    Args:
        samples: sequence of N sample dicts (``check_samples``).
        alpha_star: (N, D) and R_star: (N, 3, 3), the teacher targets of the samples.
        batch_size: B; seed: seeds the sampler.
        inverse_propensity: weight by ``inverse_propensity_weights(R_star, bins)``; else uniform.
        bins: azimuth histogram bins (App. A: 16).
    """

    def __init__(self, samples: Sequence[dict], alpha_star: torch.Tensor, R_star: torch.Tensor, batch_size: int,
                 seed: int, inverse_propensity: bool = True, bins: int = 16):
        self.samples, self.alpha_star, self.R_star = samples, alpha_star, R_star
        weights = (inverse_propensity_weights(R_star, bins) if inverse_propensity
                   else torch.ones(len(samples), dtype=torch.float64))
        self.ids = instance_ids(samples)
        self.sampler = BatchSampler(weights, self.ids, batch_size, seed)

    def batch(self, indices: torch.Tensor, device: torch.device, dtype: torch.dtype = torch.float32) -> dict:
        """The collated batch of ``samples[indices]`` with its teacher targets and min-k pairs
        (``sampling.collate``: ``alpha_star``, ``R_star``, ``allowed``)."""
        return collate(self.samples, indices, device, dtype, alpha_star=self.alpha_star, R_star=self.R_star,
                       ids=self.ids)


def fresh_seed(run_seed: int, refresh: int) -> int:
    """The render seed of fresh pool number ``refresh`` of a run seeded ``run_seed``."""
    return FRESH_SEED_BASE + 100_000 * run_seed + refresh


def fresh_pool(source: Callable[[int, int], Sequence[dict]], n: int, seed: int, teacher, camera: str,
               cache: PoolCache | None = None, **pool_options) -> TrainingPool:
    """A pool of the samples rendered by ``source(n, seed)``, targets from ``teacher.predict``;
    samples the teacher cannot lift (too few visible keypoints, ``teacher.lift``) are left out.

    Args:
        source: the renderer (``synthetic_source``); n: pool size; seed: its seed.
        teacher: a fitted teacher with ``predict``; camera: the expected camera model.
        cache: a ``PoolCache`` of this source and teacher, or None (render and lift here).
        **pool_options: ``batch_size``, ``inverse_propensity``, ``bins`` of ``TrainingPool``.
    """
    if cache is not None:
        cache.check(source, teacher)
        return TrainingPool(*cache.lifted(n, seed, camera), seed=seed, **pool_options)
    return TrainingPool(*lifted_samples(source, n, seed, teacher, camera), seed=seed, **pool_options)


def lifted_samples(source: Callable[[int, int], Sequence[dict]], n: int, seed: int, teacher,
                   camera: str) -> tuple[Sequence[dict], torch.Tensor, torch.Tensor]:
    """The samples of ``source(n, seed)`` the teacher can lift, with their targets: (samples,
    alpha* (N', D), R* (N', 3, 3)), N' <= n; arguments as ``fresh_pool``. The samples are the
    source's own sequence when every one is lifted (a ``SyntheticDataset`` stays compact)."""
    samples = source(n, seed)
    check_samples(samples, "fresh_source(...)")
    if samples[0]["camera"] != camera:
        raise ValueError(f"fresh_source renders camera {samples[0]['camera']!r}, the dataset has {camera!r}")
    lifted = lift(teacher, samples)
    alpha_star, R_star = lifted.alpha.detach().float().cpu(), lifted.R.detach().float().cpu()
    keep = lifted.fitted.cpu()
    if not bool(keep.all()):  # frames with too few visible keypoints have no targets (teacher.lift)
        samples = [samples[int(i)] for i in keep.nonzero()[:, 0]]
        alpha_star, R_star = alpha_star[keep], R_star[keep]
    return samples, alpha_star, R_star


class PoolCache:
    """The lifted fresh pools of one source and one teacher, kept for every run that asks again.

    Runs that differ only in what they learn (a benchmark's ablations: other loss weights or
    network options, the same run seed, source, pool size and teacher) train on the same
    fresh pools. Handing each of them the same cache (``train_c3dm(..., pool_cache=cache)``)
    renders and lifts each pool once; a later run gets the same samples and targets and a new
    sampler with the same seed, so its numbers are the ones it would have without the cache.
    Every pool asked for stays in memory while the cache lives: a run of S steps asks for
    S / fresh_every of them (a 200-sample car pool at 64 x 64 is about 30 MB).

    Args:
        source: the renderer (``synthetic_source``) the runs share.
        teacher: the fitted teacher the runs share; ``check`` refuses any other source or teacher.
    """

    def __init__(self, source: Callable[[int, int], Sequence[dict]], teacher):
        self.source, self.teacher = source, teacher
        self._pools: dict[tuple[int, int, str], tuple] = {}
        self._lock = threading.Lock()  # FreshPools asks from its background thread too

    def check(self, source, teacher) -> None:
        """Raises ValueError unless ``source`` and ``teacher`` are the very objects of this cache."""
        if source is not self.source or teacher is not self.teacher:
            raise ValueError("pool_cache holds the pools of another fresh_source or teacher: make one "
                             "PoolCache(fresh_source, teacher) per pair and pass that same source and teacher")

    def lifted(self, n: int, seed: int, camera: str) -> tuple[Sequence[dict], torch.Tensor, torch.Tensor]:
        """``lifted_samples(source, n, seed, teacher, camera)``, computed on the first call only."""
        key = (n, seed, camera)
        with self._lock:
            if key not in self._pools:
                self._pools[key] = lifted_samples(self.source, n, seed, self.teacher, camera)
            return self._pools[key]

    def __len__(self) -> int:
        return len(self._pools)


class FreshPools:
    """The fresh pools of one run, pool ``r`` seeded ``fresh_seed(run_seed, r)``, prefetched.

    ``get(r)`` returns pool r and starts rendering pool r + 1 in a background thread, so that
    on a multi-core CPU the renderer and ``teacher.predict`` run while the model trains.
    A pool depends only on its seed, so prefetching changes no number (same seed, same run),
    and a resumed run asks for its pool number like any other.

    Args:
        source, n, teacher, camera, cache, **pool_options: as ``fresh_pool``.
        run_seed: the run's seed (``TrainConfig.seed``).
    """

    def __init__(self, source: Callable[[int, int], Sequence[dict]], n: int, run_seed: int, teacher, camera: str,
                 cache: PoolCache | None = None, **pool_options):
        if cache is not None:
            cache.check(source, teacher)
        self.source, self.n, self.run_seed, self.teacher, self.camera = source, n, run_seed, teacher, camera
        self.cache, self.pool_options = cache, pool_options
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fresh-pool")
        self._next: tuple[int, Future] | None = None

    def _render(self, refresh: int) -> TrainingPool:
        return fresh_pool(self.source, self.n, fresh_seed(self.run_seed, refresh), self.teacher, self.camera,
                          cache=self.cache, **self.pool_options)

    def get(self, refresh: int, prefetch: bool = True) -> TrainingPool:
        """Pool number ``refresh`` (>= 0); with ``prefetch``, starts rendering ``refresh + 1``
        (pass False for the last pool of a run, so that nothing is rendered in vain)."""
        check_int(refresh, "refresh", 0)
        if self._next is not None and self._next[0] == refresh:
            pool = self._next[1].result()  # re-raises an error of the background render
        else:
            if self._next is not None:
                self._next[1].cancel()
            pool = self._render(refresh)
        self._next = (refresh + 1, self._executor.submit(self._render, refresh + 1)) if prefetch else None
        return pool

    def close(self) -> None:
        """Waits for a render still running (drops one not started) and stops the thread."""
        self._executor.shutdown(wait=True, cancel_futures=True)
        self._next = None
