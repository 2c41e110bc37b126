"""Metrics of Sec. 4 ("Benchmarks", Sec. 4.1) and two of our own for the canonical map.

| function | measures | units | paper |
|---|---|---|---|
| ``chamfer(a, b)`` | symmetric Chamfer distance of clouds as given | input units | Eq. (10) |
| ``d_pcl(pred, gt)`` | Chamfer after variance matching + multi-start rigid ICP | gt units | Sec. 4 |
| ``align_for_pcl(pred, gt)`` | the aligned prediction that ``d_pcl`` scores | gt units | Sec. 4 |
| ``fscore``, ``fscore_curve`` | F-score of aligned clouds at distance thresholds | [0, 1] | Fig. 5 |
| ``d_depth(pred, gt, mask)`` | mean abs depth error after mean/std matching in the mask | gt units | Sec. 4 |
| ``canonical_map_error`` | mean kappa angle after the best orthogonal alignment | degrees | ours |
| ``fit_kappa_alignment`` | that alignment, fitted once on training images | (3, 3) | ours |
| ``texture_errors``, ``mean_colour_errors`` | colour error of C(kappa; beta), of one mean colour | RGB | ours |

The held-out protocol that every benchmark and the demo use (splits, sizes, which metrics,
the baselines a user could build and the oracles) is ``protocol``: ``PROTOCOL``, ``HeldOut``,
``evaluate``, ``table``. Baselines: ``baselines`` (the template oracles, rigid teacher, C3DM's
clouds) and ``user_baselines`` (the teacher's keypoints made dense, the mean-shape ellipsoid).

The F-score is that of Tatarchenko et al. (2019).

Who normalises what:
- Ground-truth clouds: the benchmarks sample them on the ground-truth mesh
  (``sample_mesh_points``) and normalise them BEFORE calling ``d_pcl``, which only centres
  them. Headline numbers use isotropic normalisation (zero mean, total variance 3:
  ``gt_cloud(per_axis=False)``); App. E's zero mean and unit variance per axis
  (``normalise_gt_points``, ``gt_cloud(per_axis=True)``, in the object frame) is reported
  beside it. Why: per-axis scaling does not commute with rotation, so even the ground-truth
  surface scores far from 0 against it (car 0.50 vs 0.09); see ``baselines``' docstring.
- Predicted clouds: ``d_pcl`` centres them and matches their total variance to the ground
  truth's, then aligns them rigidly (no reflection, no further scale).
- ``chamfer``, ``fscore`` and ``fscore_curve`` compare clouds as given (pass
  ``align_for_pcl(pred, gt)`` as the prediction).
- Depth: ``d_depth`` normalises the prediction to the ground truth's mean and standard
  deviation inside the mask; the ground truth is untouched.

Inputs may be numpy arrays or torch tensors (any device); every metric computes in float64
numpy and returns Python floats (or numpy arrays, where documented). Invalid inputs raise
ValueError naming the argument.
"""
from .alignment import ICPSettings, align_for_pcl, d_pcl
from .baselines import (RigidTeacher, Similarity, c3dm_clouds, c3dm_predictions, fill_missing, gt_cloud,
                        mean_shape_depth, rigid_teacher, teacher_frame, template_clouds,
                        template_depth, template_points)
from .canonical import canonical_map_error, fit_kappa_alignment
from .depth import d_depth
from .pointclouds import chamfer, fscore, fscore_curve, normalise_gt_points, sample_mesh_points
from .protocol import PROTOCOL, HeldOut, Protocol, evaluate, own_data_split, synthetic_split, table
from .texture import mean_colour_errors, texture_errors
from .user_baselines import (ellipsoid_depth, ellipsoid_points, keypoint_hull_clouds, keypoint_hull_depth,
                             keypoint_hull_faces, mean_shape_ellipsoid)

__all__ = [
    "ICPSettings", "align_for_pcl", "canonical_map_error", "chamfer", "d_depth", "d_pcl",
    "fit_kappa_alignment", "fscore", "fscore_curve", "normalise_gt_points", "sample_mesh_points",
    # baselines (Tables 1-2) and the clouds d_pcl compares
    "RigidTeacher", "Similarity", "c3dm_clouds", "c3dm_predictions", "fill_missing", "gt_cloud",
    "mean_shape_depth", "rigid_teacher", "teacher_frame", "template_clouds",
    "template_depth", "template_points",
    # baselines a user could build without ground truth
    "ellipsoid_depth", "ellipsoid_points", "keypoint_hull_clouds", "keypoint_hull_depth", "keypoint_hull_faces",
    "mean_shape_ellipsoid", "mean_colour_errors", "texture_errors",
    # the held-out protocol
    "PROTOCOL", "HeldOut", "Protocol", "evaluate", "own_data_split", "synthetic_split", "table",
]
