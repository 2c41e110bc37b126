"""Tests of minic3dm.train, minic3dm.sampling and minic3dm.pools: the loop learns, is seeded and resumes exactly,
rejects bad data, and builds batches as App. A says (inverse propensity, other instances)."""
import dataclasses
import math
import threading
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from data_synth import get_category, make_dataset, view_rotation
from minic3dm.features import FilterBankFeatures
from minic3dm.geometry import rotation_angle
from minic3dm.losses import LossWeights, ray_projection_loss, texture_loss
from minic3dm.model import CameraSpec
from minic3dm.nrsfm.c3dpo import C3DPOConfig, fit_c3dpo
from minic3dm import recipes
from minic3dm.pools import FreshPools, PoolCache, fresh_pool, fresh_seed, synthetic_source
from minic3dm.sampling import (BatchSampler, allowed_pairs, azimuths, check_samples, collate,
                               inverse_propensity_weights, up_axis)
from minic3dm.checkpoint import load_checkpoint
from minic3dm.pools import TrainingPool
from minic3dm.train import TrainConfig, TrainResult, default_model_config, fit_c3dm, loss_terms, lr_at, train_c3dm

TINY = dict(widths=(8, 16, 16, 16), fused_channels=8, head_hidden=16, mlp_hidden=16, D_beta=4)


def tiny_config(data, D, **overrides):
    model = default_model_config(data[0], D, **TINY)
    settings = dict(batch_size=4, max_steps=4, lr=1e-3, lr_schedule="constant", seed=0, model=model, progress=False,
                    weights=LossWeights(mask_samples=100, percep_pixels=None))
    return TrainConfig(**{**settings, **overrides})


@pytest.fixture(scope="module")
def car(tiny_car):
    """12 car images and their ground-truth teacher (``tests/conftest.py``)."""
    return tiny_car


@pytest.fixture(scope="module")
def trained(car):
    """A tiny model after 50 steps on 12 car images with the ground-truth teacher."""
    return train_c3dm(car.data, car.teacher, tiny_config(car.data, D=5, max_steps=50, lr=3e-3))


def test_total_loss_decreases_over_50_iterations(trained):
    totals = [h["total"] for h in trained.history]
    priors = [h["pr"] for h in trained.history]
    assert len(totals) == 50 and all(math.isfinite(v) for v in totals)
    first, last = np.mean(totals[:10]), np.mean(totals[-10:])
    assert last < first - 0.25 * abs(first), (first, last)
    assert np.mean(priors[-10:]) < 0.85 * np.mean(priors[:10])  # the supervised term is learned, too


def test_trained_tiny_model_reconstructs_with_documented_shapes(trained, car):
    images = torch.stack([car.data[i]["image"] for i in range(3)])
    masks = torch.stack([car.data[i]["mask"] for i in range(3)])
    out = trained.reconstruct(images, masks)
    for name, shape in dict(points=(3, 3, 16, 16), depth=(3, 1, 16, 16), kappa=(3, 3, 16, 16), alpha=(3, 5),
                            R=(3, 3, 3), t=(3, 3)).items():
        value = getattr(out, name)
        assert tuple(value.shape) == shape, name
        assert torch.isfinite(value).all(), name


def test_texture_loss_on_the_first_tex_images_of_the_batch(trained, car):
    """L_tex with ``tex_images = n`` is the texture loss of the first n images alone, and differs
    from the loss over the whole batch (so the subset is really taken)."""
    batch = collate(car.data, torch.arange(4), torch.device("cpu"))
    out = trained(batch["image"], batch["mask"], CameraSpec("perspective", batch["intrinsics"]))
    extractor = FilterBankFeatures()
    only_tex = dict(w_pr=0.0, w_repro=0.0, w_percep=0.0, w_emb_align=0.0, w_mask=0.0)

    def tex(n):
        weights = LossWeights(**only_tex, tex_images=n)
        return loss_terms(trained, out, batch, None, None, None, weights, extractor, None, None)["tex"]

    def direct(n):
        net = lambda kappa, beta: trained.C(kappa, beta)
        return texture_loss(net, out.kappa[:n], out.beta[:n], batch["image"][:n], batch["mask"][:n], extractor)

    assert torch.allclose(tex(2), direct(2), atol=1e-6)
    assert torch.allclose(tex(None), direct(4), atol=1e-6)
    assert torch.allclose(tex(10), tex(None), atol=1e-6)  # more than the batch: all of it
    assert not torch.allclose(tex(2), tex(None), atol=1e-4)
    for bad in (0, 2.5):
        with pytest.raises(ValueError, match="tex_images"):
            LossWeights(tex_images=bad)



def test_projection_term_reads_the_translation_of_the_forward_pass(trained, car):
    """``loss_terms`` hands L_repro the t that ``C3DM.forward`` solved (once per step): at that t
    the term is the loss that solves t itself, and with t moved the term moves with it."""
    batch = collate(car.data, torch.arange(4), torch.device("cpu"))
    weights = LossWeights(w_pr=0.0, w_repro=1.0, w_percep=0.0, w_emb_align=0.0, w_mask=0.0, w_tex_photo=0.0,
                          w_tex_percep=0.0)
    repro = lambda o: float(loss_terms(trained, o, batch, None, None, None, weights, None, None, None)["repro"])
    with torch.no_grad():
        out = trained(batch["image"], batch["mask"], CameraSpec("perspective", batch["intrinsics"]))
        solved = float(ray_projection_loss(out.X, out.R, batch["mask"], out.K, weights.eps_ray).loss)
        assert repro(out) == pytest.approx(solved, rel=1e-6)
        assert repro(dataclasses.replace(out, t=out.t + torch.tensor([0.2, -0.1, 0.0]))) > repro(out) + 1e-4


def test_min_k_term_trains_phi_b_and_the_heads(trained, car):
    """The paper's min-k term (every loss is backpropagated): with the solved translation held
    fixed, its gradient still reaches Phi (through kappa), B and the global heads."""
    batch = collate(car.data, torch.arange(4), torch.device("cpu"))
    weights = LossWeights(w_pr=0.0, w_repro=0.0, w_percep=1.0, w_emb_align=0.0, w_mask=0.0, w_tex_photo=0.0,
                          w_tex_percep=0.0, percep_pixels=None)
    trained.zero_grad()
    out = trained(batch["image"], batch["mask"], CameraSpec("perspective", batch["intrinsics"]))
    out = dataclasses.replace(out, t=out.t.detach())
    terms = loss_terms(trained, out, batch, None, None, None, weights, FilterBankFeatures(),
                       torch.ones(4, 4, dtype=torch.bool), None)
    assert set(terms) == {"percep"}
    terms["percep"].backward()
    grad_norm = lambda module: sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None)
    assert grad_norm(trained.phi) > 0 and grad_norm(trained.B) > 0 and grad_norm(trained.heads) > 0
    trained.zero_grad()


def test_a_short_run_learns_the_training_poses_with_the_pseudo_huber_rotation_term(car):
    """150 steps on the 12 tiny car images with ``eps_R`` set (the car recipe's rotation term):
    the predicted R is 6.2 deg from the true rotation on average (seed 0; 6.9 and 9.8 on seeds
    1 and 2), from 104 deg after one step. Asserted below 12 deg: a run whose global heads stop
    learning the pose stays near 100."""
    weights = LossWeights(mask_samples=100, percep_pixels=None, eps_R=0.05)
    images = torch.stack([sample["image"] for sample in car.data])
    masks = torch.stack([sample["mask"] for sample in car.data])
    errors = {}
    for steps in (1, 150):
        model = train_c3dm(car.data, car.teacher, tiny_config(car.data, 5, max_steps=steps, weights=weights))
        with torch.no_grad():
            R = model.reconstruct(images, masks).R
        errors[steps] = float(torch.rad2deg(rotation_angle(R, car.teacher.R)).mean())
    assert errors[1] > 60, errors
    assert errors[150] < 12, errors


def test_the_car_setting_trains_its_context_layers_and_resumes_exactly(car, tmp_path):
    """The car's recipe (``minic3dm.recipes``: raw colours, Phi context, w_percep 1) through
    the loop: finite losses, the zero-initialised context layers move, resume is exact."""
    recipe = recipes.get("car")
    model = default_model_config(car.data[0], 5, **recipe.model, **TINY)
    weights = dataclasses.replace(recipe.weights, mask_samples=100, percep_pixels=None)
    config = lambda steps, path: tiny_config(car.data, 5, max_steps=steps, model=model, weights=weights,
                                             features=recipe.features, checkpoint_path=str(path))
    straight = train_c3dm(car.data, car.teacher, config(4, tmp_path / "a.pt"))
    assert all(math.isfinite(h["total"]) and h["percep"] > 0 for h in straight.history)
    assert straight.phi.context.weight.abs().max() > 0 and straight.phi.position.weight.abs().max() > 0
    train_c3dm(car.data, car.teacher, config(2, tmp_path / "b.pt"))
    resumed = train_c3dm(car.data, car.teacher, config(4, tmp_path / "b.pt"))
    assert resumed.history == straight.history


def test_fit_c3dm_returns_the_model_and_its_log_beside_it(car):
    """``fit_c3dm`` is ``train_c3dm``'s loop: the same weights, its log beside the model (the
    step count is the log's length), and ``train_c3dm``'s ``model.history`` is that log."""
    config = tiny_config(car.data, 5, max_steps=3)
    result = fit_c3dm(car.data, car.teacher, config)
    model = train_c3dm(car.data, car.teacher, config)
    assert isinstance(result, TrainResult) and result.steps == 3 and not result.stopped
    assert result.history == model.history and result.model.history == []
    for name, value in model.state_dict().items():
        assert torch.equal(value, result.model.state_dict()[name]), name


def test_lr_at_is_the_cosine_of_the_larger_progress():
    config = TrainConfig(lr=1e-3, max_steps=100, max_minutes=10.0)
    assert lr_at(config, 0) == pytest.approx(1e-3) and lr_at(config, 100) == pytest.approx(0.0, abs=1e-18)
    assert lr_at(config, 50) == pytest.approx(5e-4)
    assert lr_at(config, 0, seconds=300.0) == pytest.approx(5e-4)  # half the minutes: half-way
    assert lr_at(config, 50, seconds=6000.0) == pytest.approx(0.0, abs=1e-18)  # past the limit: 0, not back up
    assert lr_at(dataclasses.replace(config, lr_schedule="constant"), 99, 6000.0) == 1e-3


def test_a_pool_batch_carries_the_teacher_targets_and_the_min_k_pairs(car):
    """``TrainingPool.batch`` is ``collate`` plus the rows of alpha*, R* and ``allowed_pairs``:
    the step's terms from it are those of ``loss_terms`` with the three passed apart."""
    alpha, R = car.teacher.alpha.float(), car.teacher.R.float()
    pool = TrainingPool(car.data, alpha, R, batch_size=4, seed=0)
    idx = torch.tensor([3, 0, 7, 5])
    batch = pool.batch(idx, torch.device("cpu"))
    assert torch.equal(batch["alpha_star"], alpha[idx]) and torch.equal(batch["R_star"], R[idx])
    assert torch.equal(batch["allowed"], allowed_pairs(pool.ids[idx]))
    plain = collate(car.data, idx, torch.device("cpu"))
    assert set(batch) - set(plain) == {"alpha_star", "R_star", "allowed"}
    assert all(torch.equal(plain[k], batch[k]) for k in plain if k != "camera")


def test_same_seed_same_numbers_and_resume_continues_exactly(car, tmp_path):
    straight = train_c3dm(car.data, car.teacher, tiny_config(car.data, 5, max_steps=6,
                                                             checkpoint_path=str(tmp_path / "a.pt")))
    again = train_c3dm(car.data, car.teacher, tiny_config(car.data, 5, max_steps=6))
    other_seed = train_c3dm(car.data, car.teacher, tiny_config(car.data, 5, max_steps=6, seed=1))
    resumed_path = str(tmp_path / "b.pt")
    train_c3dm(car.data, car.teacher, tiny_config(car.data, 5, max_steps=3, checkpoint_path=resumed_path))
    resumed = train_c3dm(car.data, car.teacher, tiny_config(car.data, 5, max_steps=6, checkpoint_path=resumed_path))
    assert straight.history == again.history
    assert straight.history != other_seed.history
    assert resumed.history == straight.history
    for name, value in straight.state_dict().items():
        assert torch.equal(value, resumed.state_dict()[name]), name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.pt", "b.pt"]  # no temporary file left


def test_sgd_is_app_a_optimiser_with_momentum(car, tmp_path):
    """``optimiser="sgd"``: App. A's SGD with momentum 0.9 (the checkpoint holds its momentum
    buffers, Adam's holds moment estimates); it trains, on other numbers than Adam."""
    runs = {}
    for name in ("sgd", "adam"):
        path = tmp_path / f"{name}.pt"
        runs[name] = train_c3dm(car.data, car.teacher, tiny_config(car.data, 5, max_steps=3, optimiser=name,
                                                                   checkpoint_path=str(path)))
        state = load_checkpoint(path)["optimiser"]
        per_param = next(iter(state["state"].values()))
        if name == "sgd":
            assert state["param_groups"][0]["momentum"] == 0.9 and "momentum_buffer" in per_param
        else:
            assert "exp_avg" in per_param and "momentum_buffer" not in per_param
    assert all(math.isfinite(h["total"]) for h in runs["sgd"].history) and len(runs["sgd"].history) == 3
    assert runs["sgd"].history[1:] != runs["adam"].history[1:]  # the first step's loss precedes any update


def test_float64_training_is_float32_training_to_float32_rounding(car):
    """``dtype="float64"`` trains the same model in double precision: weights and batches in
    float64, the same losses; over 3 steps the terms agree with the float32 run to float32
    rounding (measured 3e-7 relative), not bit for bit."""
    runs = {dtype: train_c3dm(car.data, car.teacher, tiny_config(car.data, 5, max_steps=3, dtype=dtype))
            for dtype in ("float32", "float64")}
    assert {p.dtype for p in runs["float64"].parameters()} == {torch.float64}
    assert {p.dtype for p in runs["float32"].parameters()} == {torch.float32}
    for one, two in zip(runs["float32"].history, runs["float64"].history):
        assert max(abs(one[k] - two[k]) / abs(two[k]) for k in one if two[k]) < 1e-4
    assert runs["float32"].history != runs["float64"].history


def sphere_with_a_c3dpo_teacher():
    """(category, 16 orthographic sphere images, a C3DPO teacher of D = 1 fitted in 20 steps)."""
    category = get_category("sphere")
    data = make_dataset(category, 16, seed=5, image_size=32)
    K = torch.from_numpy(data.arrays["intrinsics"])
    kp = torch.from_numpy(data.arrays["keypoints"])
    teacher = fit_c3dpo((kp - K[:, None, :2, 2]) / K[:, None, [0], [0]], torch.from_numpy(
        data.arrays["keypoint_visibility"]), config=C3DPOConfig(n_basis=1, hidden=16, n_layers=1, n_steps=20,
                                                                batch_size=16, n_refine_steps=10), progress=False)
    return category, data, teacher


@pytest.mark.slow
def test_fresh_pools_with_a_c3dpo_teacher_resume_exactly(tmp_path):
    """Fresh samples rendered every 2 steps, teacher targets from C3DPO's predict (orthographic)."""
    category, data, teacher = sphere_with_a_c3dpo_teacher()
    source = synthetic_source(category, image_size=32)
    config = lambda steps, path: tiny_config(data, 1, max_steps=steps, fresh_pool=6, fresh_every=2,
                                             checkpoint_path=str(path))
    straight = train_c3dm(data, teacher, config(5, tmp_path / "a.pt"), fresh_source=source)
    train_c3dm(data, teacher, config(3, tmp_path / "b.pt"), fresh_source=source)
    resumed = train_c3dm(data, teacher, config(5, tmp_path / "b.pt"), fresh_source=source)
    assert len(straight.history) == 5 and resumed.history == straight.history
    for name, value in straight.state_dict().items():
        assert torch.equal(value, resumed.state_dict()[name]), name


def test_runs_sharing_a_pool_cache_render_each_pool_once_with_the_same_numbers():
    """Two runs of other loss weights on one PoolCache: the pools are rendered once, and each run
    ends with the weights and losses it has without the cache."""
    category, data, teacher = sphere_with_a_c3dpo_teacher()
    synthetic, rendered = synthetic_source(category, image_size=32), []

    def source(n, seed):
        rendered.append(seed)
        return synthetic(n, seed)

    configs = [tiny_config(data, 1, max_steps=4, fresh_pool=6, fresh_every=2, weights=weights)
               for weights in (LossWeights(mask_samples=100, percep_pixels=None),
                               LossWeights(mask_samples=100, percep_pixels=None, w_percep=0.0))]
    alone = [train_c3dm(data, teacher, config, fresh_source=source) for config in configs]
    assert sorted(rendered) == sorted(2 * [fresh_seed(0, 0), fresh_seed(0, 1)])  # two pools per run
    rendered.clear()
    cache = PoolCache(source, teacher)
    shared = [train_c3dm(data, teacher, config, fresh_source=source, pool_cache=cache) for config in configs]
    assert sorted(rendered) == [fresh_seed(0, 0), fresh_seed(0, 1)] and len(cache) == 2  # once for both runs
    assert alone[0].history != alone[1].history  # the two runs differ, and each as without the cache
    for a, b in zip(alone, shared):
        assert a.history == b.history
        for name, value in a.state_dict().items():
            assert torch.equal(value, b.state_dict()[name]), name
    with pytest.raises(ValueError, match="pool_cache holds the pools of another fresh_source or teacher"):
        train_c3dm(data, teacher, configs[0], fresh_source=synthetic, pool_cache=cache)
    with pytest.raises(ValueError, match="pool_cache keeps fresh pools: it needs config.fresh_pool > 0"):
        train_c3dm(data, teacher, tiny_config(data, 1), pool_cache=cache)


def test_bad_inputs_raise_named_errors(car):
    data, teacher = car.data, car.teacher
    samples = [data[i] for i in range(4)]
    outside = [dict(s) for s in samples]
    outside[1]["keypoints"] = outside[1]["keypoints"].clone()
    outside[1]["keypoints"][outside[1]["keypoint_visibility"].nonzero()[0, 0], 0] = 40.0  # x >= W = 32
    with pytest.raises(ValueError, match=r"dataset\[1\]\['keypoints'\].*inside the image"):
        check_samples(outside)
    empty = [dict(s) for s in samples]
    empty[2]["mask"] = torch.zeros_like(empty[2]["mask"])
    with pytest.raises(ValueError, match=r"dataset\[2\]\['mask'\] has no foreground"):
        train_c3dm(empty, teacher, tiny_config(data, 5))
    short = SimpleNamespace(basis=teacher.basis, alpha=teacher.alpha[:5], R=teacher.R[:5])
    with pytest.raises(ValueError, match="one per sample"):  # mismatched sizes: teacher vs dataset
        train_c3dm(data, short, tiny_config(data, 5))
    with pytest.raises(ValueError, match="teacher has D = 5"):
        train_c3dm(data, teacher, tiny_config(data, 3))
    for field in ("basis", "alpha", "R"):  # refused before the first step (the losses trust them)
        broken = SimpleNamespace(basis=teacher.basis.clone(), alpha=teacher.alpha.clone(), R=teacher.R.clone())
        getattr(broken, field).view(-1)[3] = float("nan")
        with pytest.raises(ValueError, match=f"teacher.{field} must be finite"):
            train_c3dm(data, broken, tiny_config(data, 5, inverse_propensity=False))
    for bad, message in ((dict(lr=0.0), "lr must be"), (dict(max_minutes=-1.0), "max_minutes must be"),
                         (dict(max_steps=0), "max_steps must be")):
        with pytest.raises(ValueError, match=message):
            TrainConfig(**bad)
    with pytest.raises(ValueError, match="must not both be None"):
        TrainConfig(max_steps=None, max_minutes=None)


def skewed_rotations(n, seed):
    """Views of a bird-like bias (side views 19x as likely as front and back views), small
    elevation and roll, expressed in a teacher frame rotated arbitrarily from the object's."""
    rng = np.random.default_rng(seed)
    azimuth = []
    while len(azimuth) < n:  # rejection sampling from p(a) ~ 1 - 0.9 cos(2a)
        a = rng.uniform(-math.pi, math.pi)
        if rng.uniform(0, 1.9) < 1 - 0.9 * math.cos(2 * a):
            azimuth.append(a)
    azimuth = torch.tensor(azimuth)
    R = view_rotation(azimuth, torch.tensor(rng.uniform(0, 0.3, n)), torch.tensor(rng.uniform(-0.05, 0.05, n)))
    frame = torch.linalg.qr(torch.tensor(rng.standard_normal((3, 3)))).Q
    frame = frame * torch.linalg.det(frame)  # a proper rotation: teacher frame = frame @ object frame
    return azimuth, (R @ frame.T).float(), frame


def test_up_axis_is_the_object_vertical_in_the_teacher_frame():
    _, R, frame = skewed_rotations(2000, seed=0)
    true_up = frame[:, 1]  # the object's y axis (vertical), seen in the teacher frame
    assert abs(float(up_axis(R) @ true_up)) > math.cos(math.radians(3))


def test_inverse_propensity_weights_flatten_a_skewed_azimuth_histogram():
    azimuth, R, _ = skewed_rotations(4000, seed=1)
    weights = inverse_propensity_weights(R, bins=16)
    g = torch.Generator().manual_seed(0)
    drawn = torch.multinomial(weights, 40000, replacement=True, generator=g)
    bins = lambda a: torch.bincount(((a + math.pi) / (2 * math.pi) * 8).long().clamp(0, 7), minlength=8).double()
    before = bins(azimuth)  # 8 bins of the TRUE azimuth, not the sampler's own estimate
    after = bins(azimuth[drawn])
    assert before.max() / before.min() > 3.5  # the data are skewed ...
    assert after.max() / after.min() < 1.25  # ... the weighted draws are close to uniform
    # The estimated azimuth is the true one up to a constant offset and a direction: the mean
    # resultant length of their difference (or sum) is ~1.
    a = azimuths(R, up_axis(R)).float()
    resultant = max(float(torch.exp(1j * (a - s * azimuth)).mean().abs()) for s in (1, -1))
    assert resultant > 0.99


def test_batches_pair_different_instances():
    ids = torch.arange(30) % 6  # 30 images of 6 instances
    sampler = BatchSampler(torch.ones(30, dtype=torch.float64), ids, batch_size=5, seed=0)
    for _ in range(200):
        batch = sampler.sample()
        assert len(set(ids[batch].tolist())) == 5  # five distinct instances
    crowded = BatchSampler(torch.ones(30, dtype=torch.float64), ids, batch_size=8, seed=0).sample()
    assert len(set(crowded.tolist())) == 8 and len(set(ids[crowded].tolist())) == 6  # all instances used
    allowed = allowed_pairs(ids[crowded])
    same = ids[crowded][:, None] == ids[crowded][None, :]
    assert torch.equal(allowed, ~same) and not allowed.diagonal().any()


def test_prefetched_fresh_pools_equal_the_pools_rendered_in_place(car):
    """FreshPools renders pool r + 1 in the background: the pools must be those of fresh_pool."""
    rendered = {}  # seed -> name of the thread that rendered it
    synthetic = synthetic_source(car.category, image_size=32)

    def source(n, seed):
        rendered[seed] = threading.current_thread().name
        return synthetic(n, seed)

    lifter = SimpleNamespace(predict=lambda kp, vis, intrinsics=None: SimpleNamespace(
        alpha=kp.flatten(1)[:, :2], R=torch.eye(3).expand(len(kp), 3, 3)))  # a stand-in teacher.predict
    pools = FreshPools(source, 5, 3, lifter, "perspective", batch_size=2)
    try:
        got = [(r, pools.get(r)) for r in (0, 1)] + [(3, pools.get(3, prefetch=False))]  # 3: a jump, as on resume
    finally:
        pools.close()
    assert not any(t.name.startswith("fresh-pool") for t in threading.enumerate())
    main = threading.current_thread().name
    # pool 2 was prefetched and then dropped by the jump: rendered or cancelled, either is right
    assert [rendered.get(fresh_seed(3, r)) for r in (0, 1, 3, 4)] == [main, "fresh-pool_0", main, None]
    for r, pool in got:
        expected = fresh_pool(synthetic, 5, fresh_seed(3, r), lifter, "perspective", batch_size=2)
        assert len(pool.samples) == len(expected.samples) == 5
        assert torch.equal(pool.alpha_star, expected.alpha_star)
        assert all(torch.equal(a["image"], b["image"]) for a, b in zip(pool.samples, expected.samples))
    assert not torch.equal(got[0][1].alpha_star, got[1][1].alpha_star)

    def first_only(n, seed):  # a renderer that fails after the first pool
        if seed != fresh_seed(3, 0):
            raise RuntimeError(f"render {seed} failed in {threading.current_thread().name}")
        return synthetic(n, seed)

    failing = FreshPools(first_only, 5, 3, lifter, "perspective", batch_size=2)
    try:
        failing.get(0)
        with pytest.raises(RuntimeError, match=f"render {fresh_seed(3, 1)} failed in fresh-pool"):
            failing.get(1)
        with pytest.raises(ValueError, match="refresh must be an int >= 0"):
            failing.get(-1)
    finally:
        failing.close()
