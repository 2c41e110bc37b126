"""An occlusion-heavy rigid category: a ball with radial spikes, built through ``Category.from_mesh``.

The keypoints sit on the ball between the spikes, so a view sees only those on the near side
that no spike hides: about 3 to 7 of 12, and some views fewer than 3. Rigid structure from motion
on such data is well posed over many views but hard for methods that need most keypoints in
every frame; the NR-SFM tests and ``benchmarks/bench_nrsfm.py`` use it for that reason. It goes
through the same path as a user's own mesh (``Category.from_mesh``), so it also tests that path.
"""
from __future__ import annotations

import numpy as np
import trimesh

from data_synth.cameras import Camera
from data_synth.categories import Category, default_camera
from data_synth.viewpoints import Viewpoint

# Spike directions: the 6 axis directions and 4 of the cube's diagonals, not symmetric as a set,
# so no rotation of the ball maps its keypoints onto each other.
_SPIKES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1],
                    [1, 1, 1], [-1, 1, -1], [1, -1, -1], [-1, -1, 1]], dtype=np.float64)
# Keypoints on the ball, between the spikes (unit directions; radius 1).
_KEYPOINTS = np.array([[1, 1, 0], [1, -1, 0], [-1, 1, 0], [-1, -1, 0], [1, 0, 1], [-1, 0, 1],
                       [1, 0, -1], [-1, 0, -1], [0, 1, 1], [0, -1, 1], [0, 1, -0.4], [0, -1, -0.4]],
                      dtype=np.float64)


def spiky_mesh(spike_length: float = 1.5, spike_width: float = 0.2, subdivisions: int = 4) -> trimesh.Trimesh:
    """A unit ball whose surface rises into ten narrow spikes: radius ``1 + L exp(-(1 - cos a) / w^2)``
    for the angle ``a`` to the nearest spike direction. A radial displacement of an icosphere, so
    the mesh is watertight and star-shaped about its centre (``from_mesh`` maps it one to one)."""
    ball = trimesh.creation.icosphere(subdivisions=subdivisions)
    directions = ball.vertices / np.linalg.norm(ball.vertices, axis=1, keepdims=True)
    spikes = _SPIKES / np.linalg.norm(_SPIKES, axis=1, keepdims=True)
    cosines = directions @ spikes.T  # (V, 10)
    radius = 1.0 + spike_length * np.exp(-(1.0 - cosines) / spike_width ** 2).max(1)
    return trimesh.Trimesh(directions * radius[:, None], ball.faces, process=False)


def spiky(camera: str = "orthographic") -> Category:
    """The spiky ball as a rigid ``Category`` with 12 keypoints on the ball, any viewpoint.

    Args:
        camera: ``"orthographic"`` or ``"perspective"``.
    """
    keypoints = {f"kp{n:02d}": k / np.linalg.norm(k) for n, k in enumerate(_KEYPOINTS)}
    if camera == "perspective":
        # Twice the default distance and focal length: the same image size at the ball, but a
        # spike tip 2.5 units from the centre stays 5.5 units from the camera instead of 1.5,
        # so a view sees about as many keypoints as the orthographic camera does.
        camera = Camera("perspective", focal=140.0, image_size=64, distance=8.0)
    else:  # the plain default camera, not one fitted to the spikes: the tips may leave the image
        camera = default_camera(camera)
    return Category.from_mesh(spiky_mesh(), keypoints=keypoints, camera=camera,
                              viewpoint=Viewpoint(azimuth=(-180.0, 180.0), elevation=(-60.0, 60.0)),
                              name=f"spiky-{camera.model}")
