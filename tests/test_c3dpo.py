"""C3DPO (``minic3dm.nrsfm.fit_c3dpo``): recovered 3D keypoints against ground truth.

Thresholds were set from measurement (1 CPU thread, torch 2.13) with a margin, and are far
below the flat-depth baseline that knows nothing about 3D; each comment states both numbers.
"""
import dataclasses
import math

import pytest
import torch

from data_synth.dataset import make_dataset
from data_synth.lowrank import random_lowrank_keypoints
from minic3dm.geometry import project_perspective, unproject_orthographic
from minic3dm.nrsfm.c3dpo import C3DPOConfig, C3DPOResult, fit_c3dpo
from minic3dm.nrsfm.c3dpo_refine import converged
from minic3dm.nrsfm.metrics import flat_depth_baseline, normalised_error, rotation_error

SMALL = C3DPOConfig(n_basis=8, n_steps=300, n_refine_steps=500)


@pytest.fixture(scope="module")
def face():
    """240 rendered ``face`` frames (orthographic, 45 keypoints, yaw within +-60 deg), split
    200 / 40, with the keypoints in canonical image-plane units like the ground truth."""
    ds = make_dataset("face", 240, seed=3, progress=False).arrays
    K = torch.from_numpy(ds["intrinsics"])
    y = unproject_orthographic(torch.from_numpy(ds["keypoints"]), K)
    v = torch.from_numpy(ds["keypoint_visibility"])
    X = torch.from_numpy(ds["keypoints_3d"])
    return y, v, X


@pytest.fixture(scope="module")
def face_fit(face):
    y, v, _ = face
    return fit_c3dpo(y[:200], v[:200], config=SMALL, seed=0, progress=False)


@pytest.mark.slow
def test_face_reconstruction(face, face_fit):
    # Measured: 0.033 (flat depth 0.30). Threshold 0.06.
    y, v, X = face
    r = face_fit
    N, K = 200, y.shape[1]
    assert r.basis.shape == (SMALL.n_basis + 1, K, 3)
    assert r.alpha.shape == (N, SMALL.n_basis) and r.R.shape == (N, 3, 3) and r.t.shape == (N, 3)
    assert torch.allclose(r.R @ r.R.transpose(1, 2), torch.eye(3).expand(N, 3, 3), atol=1e-4)
    assert torch.all(torch.linalg.det(r.R) > 0)
    assert torch.all(r.t[:, 2] == 0)
    error = normalised_error(r.keypoints_3d, X[:200], v[:200]).mean().item()
    flat = normalised_error(flat_depth_baseline(y[:200].nan_to_num()), X[:200], v[:200]).mean().item()
    assert error < 0.06 and flat > 0.25
    # The model reprojects onto the visible keypoints: y = (R X)_xy + t_xy.
    residual = (r.keypoints_3d[..., :2] - y[:200]).norm(dim=-1)[v[:200]]
    assert residual.mean() < 0.02 * y[:200][v[:200]].std()


@pytest.mark.slow
def test_face_predict_held_out(face, face_fit):
    # Measured: 0.036 on 40 held-out frames (flat depth 0.30). Threshold 0.07.
    y, v, X = face
    r = face_fit.predict(y[200:], v[200:])
    assert isinstance(r, C3DPOResult) and r.keypoints_3d.shape == (40, y.shape[1], 3)
    assert torch.equal(r.basis, face_fit.basis)
    assert normalised_error(r.keypoints_3d, X[200:], v[200:]).mean().item() < 0.07


def _perspective_lowrank(n: int, seed: int):
    """Low-rank shapes (unit RMS mean, 3 modes of 20%) seen by a perspective camera from
    random views, 3 units away (f = 100 px, 64 px image)."""
    d = random_lowrank_keypoints(n_frames=n, n_keypoints=12, n_modes=3, magnitude=0.2, seed=seed)
    K = torch.tensor([[100.0, 0.0, 32.0], [0.0, 100.0, 32.0], [0.0, 0.0, 1.0]])
    X_cam = d["keypoints_3d"] + torch.tensor([0.0, 0.0, 3.0])
    return project_perspective(X_cam, K), K, X_cam


@pytest.mark.slow
def test_perspective_beats_flat_depth():
    # Measured: 0.016 (flat depth 0.49, both with the per-sample scale alignment of the
    # metric). Threshold 0.05.
    y, K, X = _perspective_lowrank(300, seed=1)
    r = fit_c3dpo(y, None, camera=K, config=C3DPOConfig(n_basis=3, n_steps=300, n_refine_steps=500),
                  progress=False)
    assert r.camera == "perspective" and torch.all(r.t[:, 2] > 0)
    mean_shape_radius = r.basis[0].pow(2).sum(-1).mean().sqrt()
    assert abs(mean_shape_radius.item() - 1) < 1e-4  # the documented scale convention
    error = normalised_error(r.keypoints_3d, X, scale_align=True).mean().item()
    h = torch.linalg.solve(K, torch.cat([y, torch.ones_like(y[..., :1])], -1).transpose(1, 2)).transpose(1, 2)
    flat = normalised_error(flat_depth_baseline(h[..., :2]), X, scale_align=True).mean().item()
    assert error < 0.05 and flat > 0.4


@pytest.mark.slow
def test_determinism():
    d = random_lowrank_keypoints(n_frames=64, n_keypoints=8, n_modes=2, seed=0)
    cfg = C3DPOConfig(n_basis=2, n_steps=20, n_refine_steps=20, batch_size=32, hidden=32, n_layers=1)
    a = fit_c3dpo(d["keypoints"], d["visibility"], config=cfg, seed=5, progress=False)
    b = fit_c3dpo(d["keypoints"], d["visibility"], config=cfg, seed=5, progress=False)
    c = fit_c3dpo(d["keypoints"], d["visibility"], config=cfg, seed=6, progress=False)
    assert torch.equal(a.keypoints_3d, b.keypoints_3d) and torch.equal(a.basis, b.basis)
    assert a.history == b.history
    assert not torch.equal(a.keypoints_3d, c.keypoints_3d)


def test_invisible_keypoints_may_hold_nan():
    d = random_lowrank_keypoints(n_frames=64, n_keypoints=8, n_modes=2, seed=0)
    y, v = d["keypoints"].clone(), d["visibility"].clone()
    v[:, 0] = False
    y[:, 0] = math.nan
    cfg = C3DPOConfig(n_basis=2, n_steps=5, n_refine_steps=5, batch_size=16, hidden=16, n_layers=1)
    r = fit_c3dpo(y, v, config=cfg, progress=False)
    assert torch.isfinite(r.keypoints_3d).all()


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda y, v: (y[..., :1], v), "keypoints"),
        (lambda y, v: (y[0], v), "keypoints"),
        (lambda y, v: (y, v[:, :-1]), "visibility"),
        (lambda y, v: (y.index_put((torch.tensor([3]), torch.tensor([1])), torch.tensor(math.nan)), v), "keypoints"),
        (lambda y, v: (y, v.index_put((torch.tensor([2]),), torch.tensor(False))), "visibility"),
    ],
)
def test_bad_inputs_raise(change, match):
    d = random_lowrank_keypoints(n_frames=16, n_keypoints=8, n_modes=2, seed=0)
    y, v = change(d["keypoints"], d["visibility"])
    with pytest.raises(ValueError, match=match):
        fit_c3dpo(y, v, progress=False)


@pytest.mark.parametrize("camera", ["perspective", "weak", torch.eye(2), torch.eye(3).expand(5, 3, 3), [[1, 0]],
                                    torch.zeros(3, 3)])
def test_bad_camera_raises(camera):
    d = random_lowrank_keypoints(n_frames=16, n_keypoints=8, n_modes=2, seed=0)
    with pytest.raises(ValueError, match="camera"):
        fit_c3dpo(d["keypoints"], d["visibility"], camera=camera, progress=False)


@pytest.mark.parametrize("field, value", [("n_basis", -1), ("n_steps", -1), ("lr", float("nan")),
                                          ("n_refine_steps", 1.5), ("canonicalization_weight", -1.0)])
def test_bad_config_raises(field, value):
    d = random_lowrank_keypoints(n_frames=16, n_keypoints=8, n_modes=2, seed=0)
    with pytest.raises(ValueError, match=field):
        fit_c3dpo(d["keypoints"], d["visibility"], config=C3DPOConfig(**{field: value}), progress=False)


def test_diverging_fit_stops_with_a_named_error():
    """The losses trust their inputs, so a diverged fit must stop at the loop's loss check, not return NaN."""
    d = random_lowrank_keypoints(n_frames=32, n_keypoints=8, n_modes=2, seed=0)
    cfg = C3DPOConfig(n_basis=2, n_steps=10, n_refine_steps=5, batch_size=16, hidden=16, n_layers=1, lr=1e30)
    with pytest.raises(ValueError, match="C3DPO diverged: the stage-1 loss is nan"):
        fit_c3dpo(d["keypoints"], d["visibility"], config=cfg, progress=False)


def test_predict_checks_camera_arguments():
    d = random_lowrank_keypoints(n_frames=32, n_keypoints=8, n_modes=2, seed=0)
    cfg = C3DPOConfig(n_basis=2, n_steps=5, n_refine_steps=5, batch_size=16, hidden=16, n_layers=1)
    r = fit_c3dpo(d["keypoints"], d["visibility"], config=cfg, progress=False)
    with pytest.raises(ValueError, match="intrinsics"):
        r.predict(d["keypoints"], d["visibility"], intrinsics=torch.eye(3))
    with pytest.raises(ValueError, match="keypoints"):
        r.predict(d["keypoints"][..., :1], d["visibility"])


def test_converged_compares_the_means_of_two_windows():
    assert not converged([1.0] * 99, 0.01, window=50)  # fewer than two windows
    assert converged([1.0] * 100, 0.01, window=50)
    assert not converged([2.0] * 50 + [1.0] * 50, 0.01, window=50)
    assert converged([1.005] * 50 + [1.0] * 50, 0.01, window=50)
    assert not converged([1.0] * 101, 0.01, window=50)  # checked every window steps only
    assert not converged([1.0] * 100, 0.0, window=50)  # tol 0: never


@pytest.mark.slow
def test_refinement_stops_when_converged_at_the_same_accuracy():
    # Perspective random views, 300 frames: each refinement round stopped on convergence (the
    # default refine_tol) against every step (refine_tol 0). Measured: every step 1500 steps, R*
    # error 2.420 deg, normalised error 0.0156; converged 800 steps, 2.420 deg, 0.0156.
    # Thresholds: fewer than 0.7 x the steps, within 0.2 deg and 0.005.
    y, K, X = _perspective_lowrank(300, seed=1)
    R_true = random_lowrank_keypoints(n_frames=300, n_keypoints=12, n_modes=3, magnitude=0.2, seed=1)["R"]
    config = C3DPOConfig(n_basis=3, n_steps=300, n_refine_steps=500)
    fits = {tol: fit_c3dpo(y, None, camera=K, config=dataclasses.replace(config, refine_tol=tol), progress=False)
            for tol in (0.0, config.refine_tol)}
    steps = {tol: len(f.history["refine"]) for tol, f in fits.items()}
    angle = {tol: rotation_error(f.R, R_true).mean().item() for tol, f in fits.items()}
    error = {tol: normalised_error(f.keypoints_3d, X, flip=False, scale_align=True).mean().item()
             for tol, f in fits.items()}
    tol = config.refine_tol
    assert steps[0.0] == 3 * 500 and steps[tol] < 0.7 * steps[0.0]
    assert angle[tol] < angle[0.0] + 0.2 and error[tol] < error[0.0] + 0.005


@pytest.mark.slow
def test_mirror_start_recovers_the_handedness(monkeypatch):
    # The rigid factorisation fixes the shape only up to a reflection. Started from the
    # wrong-handed (mirrored) shape, a single fit ends wrong-handed; mirror_start also fits
    # from the reflection of that start and keeps the lower final loss. Measured (no flip
    # forgiven): single fit 0.84, mirror_start 0.016. Thresholds 0.3 / 0.05.
    import minic3dm.nrsfm.c3dpo as c3dpo
    y, K, X = _perspective_lowrank(300, seed=1)
    rigid = c3dpo._rigid_mean_shape
    monkeypatch.setattr(c3dpo, "_rigid_mean_shape", lambda views: rigid(views) * torch.tensor([1.0, 1.0, -1.0]))
    config = C3DPOConfig(n_basis=3, n_steps=300, n_refine_steps=500)
    errors = {}
    for mirror_start in (False, True):
        r = fit_c3dpo(y, None, camera=K, config=C3DPOConfig(**{**config.__dict__, "mirror_start": mirror_start}),
                      progress=False)
        errors[mirror_start] = normalised_error(r.keypoints_3d, X, flip=False, scale_align=True).mean().item()
    assert errors[False] > 0.3 and errors[True] < 0.05


@pytest.mark.slow
def test_hidden_behind_picks_the_handedness_self_occlusion_shows(face, face_fit):
    # Orthographic keypoints fit a shape and its mirror image equally well; the hidden keypoints
    # (self-occluded) must lie behind the visible ones. With hidden_behind the fit is the
    # ground truth's handedness (no depth flip forgiven); without, the same fit or its mirror.
    # Measured: 0.033 without flip (mirrored: ~1.2). Threshold 0.06.
    y, v, X = face
    vis, hid = v[:200].float(), (~v[:200]).float()
    both = hid.sum(1) > 0  # frames with hidden keypoints (all frames have visible ones)

    def depth_gap(Y):  # mean depth of the hidden keypoints minus that of the visible ones
        z = Y[..., 2]
        return ((z * hid).sum(1) / hid.sum(1).clamp(min=1) - (z * vis).sum(1) / vis.sum(1))[both].mean()

    assert both.sum() > 20
    assert depth_gap(X[:200]) > 0.1  # the renderer's convention: hidden keypoints are farther
    assert depth_gap(face_fit.keypoints_3d) > 0.1
    assert normalised_error(face_fit.keypoints_3d, X[:200], v[:200], flip=False).mean().item() < 0.06
    held_out = face_fit.predict(y[200:], v[200:])
    assert held_out.reflected == face_fit.reflected
    assert normalised_error(held_out.keypoints_3d, X[200:], v[200:], flip=False).mean().item() < 0.07
    plain = fit_c3dpo(y[:200], v[:200], config=C3DPOConfig(**{**SMALL.__dict__, "hidden_behind": False}), seed=0,
                      progress=False)
    Z = torch.tensor([1.0, 1.0, -1.0])
    expected = plain.keypoints_3d * Z if face_fit.reflected else plain.keypoints_3d
    assert torch.allclose(face_fit.keypoints_3d, expected, atol=1e-4)


@pytest.mark.slow
def test_hidden_behind_mirrors_a_fit_that_started_mirrored(face, monkeypatch):
    # Started from the mirror image of the rigid shape, the fit ends mirrored; hidden_behind
    # then reflects basis and rotations, for the fit and for predict (Phi's rotations mirrored).
    # Measured without flip: plain 0.60, hidden_behind 0.036 / held out 0.036. Thresholds 0.5 / 0.06 / 0.07.
    import minic3dm.nrsfm.c3dpo as c3dpo
    y, v, X = face
    rigid = c3dpo._rigid_mean_shape
    monkeypatch.setattr(c3dpo, "_rigid_mean_shape", lambda views: rigid(views) * torch.tensor([1.0, 1.0, -1.0]))
    fits = {flag: fit_c3dpo(y[:200], v[:200], config=C3DPOConfig(**{**SMALL.__dict__, "hidden_behind": flag}),
                            seed=0, progress=False) for flag in (False, True)}
    error = lambda r, n: normalised_error(r.keypoints_3d, X[n], v[n], flip=False).mean().item()
    assert not fits[False].reflected and error(fits[False], slice(0, 200)) > 0.5
    assert fits[True].reflected and error(fits[True], slice(0, 200)) < 0.06
    assert torch.linalg.det(fits[True].R).min() > 0.99
    assert error(fits[True].predict(y[200:], v[200:]), slice(200, 240)) < 0.07
