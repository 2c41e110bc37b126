"""Tests for your own mesh as a category (data_synth.meshes, Category.from_mesh): open and
multi-part meshes, the refusals, default keypoints, the fitted camera, PyVista's shipped meshes."""
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

import data_synth
from data_synth.cameras import Camera
from data_synth.categories import Category, default_camera, sphere_mesh
from data_synth.meshes import (DEFAULT_KEYPOINTS, FIT_RADIUS, MeshError, farthest_hits, hull_loss)
from data_synth.spiky import spiky


def two_boxes() -> trimesh.Trimesh:
    """Two unit cubes side by side, face to face, sharing no vertex: together a 2 x 1 x 1 box."""
    return trimesh.util.concatenate([trimesh.creation.box().apply_translation((-0.5, 0, 0)),
                                     trimesh.creation.box().apply_translation((0.5, 0, 0))])


def holed_ball() -> trimesh.Trimesh:
    """A unit icosphere with the faces around +z removed: an open surface with a round hole."""
    ball = trimesh.creation.icosphere(subdivisions=3)
    ball.update_faces(ball.triangles_center[:, 2] < 0.9)
    return ball


def limbs() -> trimesh.Trimesh:
    """A small ball with four long thin limbs, five overlapping parts."""
    body = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    arms = [trimesh.creation.box(extents=e).apply_translation(t) for e, t in
            [((3, .15, .15), (1.7, 0, 0)), ((3, .15, .15), (-1.7, 0, 0)), ((.15, 2.5, .15), (0, 1.5, 0)),
             ((.15, .15, 2), (0, 0, 1.2))]]
    return trimesh.util.concatenate([body, *arms])


def design_hull(category) -> trimesh.Trimesh:
    return trimesh.Trimesh(category.template_design_vertices.double().numpy(), category.faces.numpy(), process=False)


# ----------------------------------------------------------------------------- what is accepted


def test_two_boxes_without_a_shared_vertex_give_their_union():
    c = Category.from_mesh(two_boxes(), keypoints=0)
    P = c.template_design_vertices.double()
    half = torch.tensor([1.0, 0.5, 0.5], dtype=torch.float64)
    assert (P.abs() <= half + 1e-6).all()  # inside the 2 x 1 x 1 box, and on its surface
    assert ((P.abs() - half).abs() < 1e-6).any(-1).all()
    assert abs(design_hull(c).volume - 2.0) < 0.05


def test_an_open_mesh_has_its_hole_capped():
    mesh = holed_ball()
    assert not mesh.is_watertight
    c = Category.from_mesh(mesh, keypoints=0)
    assert 0.0 < c.template.missed_fraction < 0.1
    r = (c.template_design_vertices.double() - c.template.centre).norm(dim=-1)
    assert float((r - 1).abs().max()) < 0.06  # the cap follows the sphere over the hole
    ds = data_synth.make_dataset(c, n=8, seed=0, image_size=32)
    assert ds.arrays["mask"].any((1, 2, 3)).all()


def test_a_torus_like_shape_is_capped_and_a_thin_ring_refused():
    fat = Category.from_mesh(trimesh.creation.torus(major_radius=1.0, minor_radius=0.8), keypoints=0)
    assert 0.15 < fat.template.missed_fraction < 0.25  # the rays through the hole, along the axis
    with pytest.raises(MeshError, match=r"70% of the rays from the centre .* do not surround the centre.*centre="):
        Category.from_mesh(trimesh.creation.torus(major_radius=1.0, minor_radius=0.3))


def test_an_l_shape_is_seen_from_its_largest_part():
    """The centroid of an L lies outside it; the centre of its largest part surrounds every ray."""
    L = trimesh.util.concatenate([trimesh.creation.box(extents=(2, .5, .5)).apply_translation((0.75, 0, 0)),
                                  trimesh.creation.box(extents=(.5, 2, .5)).apply_translation((0, 0.75, 0))])
    c = Category.from_mesh(L, keypoints=0)
    assert c.template.missed_fraction == 0.0
    torch.testing.assert_close(c.template.centre, torch.tensor([0.75, 0.0, 0.0], dtype=torch.float64))
    with pytest.raises(MeshError, match="do not surround the centre"):
        Category.from_mesh(L, keypoints=0, centre=(0.375, 0.375, 0.0))


def test_a_scene_is_merged():
    scene = trimesh.Scene([trimesh.creation.box().apply_translation((-0.5, 0, 0)),
                           trimesh.creation.box().apply_translation((0.5, 0, 0))])
    c = Category.from_mesh(scene, keypoints=0)
    assert abs(design_hull(c).volume - 2.0) < 0.05


def test_what_the_radial_hull_loses_on_a_concave_mesh():
    """A box is its own radial hull; the L's inner corner is bridged over a little (its union
    volume is 0.875); a ring-shaped nut (Chamfer in test_pyvista_meshes) loses its hole."""
    box = trimesh.creation.box()
    assert abs(design_hull(Category.from_mesh(box, keypoints=0)).volume - 1.0) < 0.01
    L = trimesh.util.concatenate([trimesh.creation.box(extents=(2, .5, .5)).apply_translation((0.75, 0, 0)),
                                  trimesh.creation.box(extents=(.5, 2, .5)).apply_translation((0, 0.75, 0))])
    volume = design_hull(Category.from_mesh(L, keypoints=0)).volume
    assert 0.9 < volume < 1.0  # > 0.875: the corner between the arms is filled in
    loss = hull_loss(box, design_hull(Category.from_mesh(box, keypoints=0)), n=2000)
    assert loss["mesh_to_hull"] < 0.03 and loss["hull_to_mesh"] < 0.03  # the sampling floor


# ----------------------------------------------------------------------------- what is refused


def _flat_square() -> trimesh.Trimesh:
    return trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]], process=False)


@pytest.mark.parametrize("mesh, message", [
    (trimesh.Trimesh(), r"mesh is empty \(0 vertices, 0 faces\)"),
    (trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0], [0, 0, 1]], [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]],
                     process=False), r"mesh vertices must be finite: 1 are not \(vertex 2"),
    (trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], process=False), "single flat triangle"),
    (_flat_square(), "mesh is flat: all its 4 vertices lie in one plane"),
    (trimesh.creation.box(extents=(1, 1, 0)), "mesh is flat"),
])
def test_bad_meshes_get_named_errors(mesh, message):
    with pytest.raises(MeshError, match=message):
        Category.from_mesh(mesh)


def test_bad_arguments():
    with pytest.raises(ValueError, match="mesh must be a trimesh.Trimesh"):
        Category.from_mesh(np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"keypoints as a count must be in \[0, 2562\], got -1"):
        Category.from_mesh(trimesh.creation.box(), keypoints=-1)
    with pytest.raises(ValueError, match="keypoints must be a dict .* or an int count"):
        Category.from_mesh(trimesh.creation.box(), keypoints=[[1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match=r"centre must be a finite \(3,\) point"):
        Category.from_mesh(trimesh.creation.box(), centre=(0.0, np.nan, 0.0))


# ----------------------------------------------------------------------------- default keypoints


def test_default_keypoints_are_repeatable_and_spread():
    a, b = Category.from_mesh(limbs()), Category.from_mesh(limbs())
    assert len(a.keypoint_names) == DEFAULT_KEYPOINTS and a.keypoint_names[0] == "kp00"
    torch.testing.assert_close(a.keypoint_kappa, b.keypoint_kappa)
    kp = a.keypoints_on(a.template_design_vertices)  # (K, 3) mesh coordinates
    tips = torch.tensor([[3.2, 0, 0], [-3.2, 0, 0], [0, 2.75, 0], [0, 0, 2.2]])
    # the limb tips come first; the hull ends a 0.15-wide limb 3.2 from the centre short of its
    # tip, where it is thinner than the sphere mesh's spacing between directions (about 4 deg)
    assert (torch.cdist(tips, kp[:4]).min(1).values < 0.45).all()
    gaps = torch.cdist(kp, kp) + 1e9 * torch.eye(len(kp))
    assert float(gaps.min()) > 0.1 * float(kp.norm(dim=-1).max())  # no two keypoints bunch up


def test_keypoints_as_a_count_or_a_dict():
    c = Category.from_mesh(two_boxes(), keypoints=5)
    assert c.keypoint_names == ("kp00", "kp01", "kp02", "kp03", "kp04")
    d = Category.from_mesh(two_boxes(), keypoints={"left": [-1.0, 0.0, 0.0], "right": [1.0, 0.0, 0.0]})
    assert d.keypoint_names == ("left", "right")
    assert Category.from_mesh(two_boxes(), keypoints={}).keypoint_names == ()


@pytest.mark.parametrize("make", [limbs, holed_ball, two_boxes])
def test_default_keypoints_are_mostly_visible(make):
    """The teacher needs at least 3 visible keypoints a view: 16 give that in nearly every view."""
    ds = data_synth.make_dataset(Category.from_mesh(make()), n=64, seed=0, image_size=64)
    visible = ds.arrays["keypoint_visibility"].sum(1)
    assert (visible >= 3).mean() >= 0.95 and visible.mean() >= 5


# ----------------------------------------------------------------------------- the camera fits


@pytest.mark.parametrize("model", ["perspective", "orthographic"])
@pytest.mark.parametrize("make", [lambda: trimesh.creation.box(extents=(12, 1, 1)), limbs])
def test_the_default_camera_fits_long_meshes_on_every_seed(make, model):
    c = Category.from_mesh(make(), camera=model, keypoints=4)
    assert c.camera.distance > default_camera(model).distance  # it moved back
    for seed in range(40):
        mask = data_synth.make_dataset(c, n=4, seed=seed, image_size=32).arrays["mask"][:, 0]
        border = mask[:, 0].any() | mask[:, -1].any() | mask[:, :, 0].any() | mask[:, :, -1].any()
        assert mask.any((1, 2)).all() and not border, seed  # in front of the camera, inside the image


def test_a_mesh_that_fits_keeps_the_default_camera():
    c = Category.from_mesh(trimesh.creation.icosphere(subdivisions=2), camera="orthographic")
    assert float(c.shape().norm(dim=-1).max()) <= FIT_RADIUS
    assert c.camera == default_camera("orthographic")
    given = Camera("perspective", focal=50.0, image_size=64, distance=3.0)
    assert Category.from_mesh(limbs(), camera=given).camera == given  # a Camera is used as is


def test_closed_meshes_keep_the_built_in_radial_map():
    """Built-in spiky goes through from_mesh: its template is still the farthest hit from the
    volume centroid and its camera the plain default (so its images are unchanged)."""
    assert spiky("orthographic").camera == Camera("orthographic", focal=22.0, image_size=64, distance=4.0)
    assert spiky("perspective").camera == Camera("perspective", focal=140.0, image_size=64, distance=8.0)
    mesh = trimesh.creation.box(extents=(2.0, 1.0, 1.5)).apply_translation((0.2, -0.1, 0.3))
    c = Category.from_mesh(mesh, keypoints={"x": [1.2, -0.1, 0.3]}, camera=default_camera("perspective"))
    kappa = sphere_mesh()[0]
    centroid = torch.tensor(mesh.center_mass, dtype=torch.float64)
    r = farthest_hits(torch.tensor(mesh.triangles, dtype=torch.float64) - centroid, kappa)
    torch.testing.assert_close(c.template_design_vertices, (centroid + kappa * r[:, None]).float(), rtol=0, atol=0)


# ----------------------------------------------------------------------------- PyVista's meshes


def _pyvista_meshes() -> list[Path]:
    """The surface meshes PyVista ships inside its package (no download)."""
    pyvista = pytest.importorskip("pyvista")
    folder = Path(pyvista.__file__).parent / "examples"
    return sorted(p for p in folder.glob("*.ply"))


@pytest.mark.parametrize("name", ["airplane", "ant", "nut", "sphere"])
def test_pyvista_meshes(name):
    files = {p.stem: p for p in _pyvista_meshes()}
    if name not in files:
        pytest.skip(f"this PyVista does not ship {name}.ply")
    mesh = trimesh.load(files[name], process=False)
    c = Category.from_mesh(mesh, name=name)
    ds = data_synth.make_dataset(c, n=32, seed=1, image_size=64)
    visible = ds.arrays["keypoint_visibility"].sum(1)
    assert (visible >= 3).mean() >= 0.95, name
    loss = hull_loss(mesh, design_hull(c), n=2000)
    if name == "nut":  # the through-hole and the thread are capped
        assert loss["mesh_to_hull"] > 0.025
    else:
        assert loss["mesh_to_hull"] < 0.025, (name, loss)


# ----------------------------------------------------------------------------- files and the preview


def test_load_mesh_and_preview_draw_default_keypoints(tmp_path, capsys):
    from data_synth.__main__ import main
    from data_synth.meshes import load_mesh
    path = tmp_path / "boxes.obj"
    two_boxes().export(path)
    assert len(load_mesh(path).faces) == 24
    out = tmp_path / "grid.png"
    main(["preview", "--mesh", str(path), "--keypoints", "6", "--n", "2", "--image-size", "16", "--out", str(out)])
    assert out.stat().st_size > 0 and "wrote" in capsys.readouterr().out
    for bad, message in ((tmp_path / "none.ply", "no such file"), (tmp_path / "grid.png", "not a mesh file")):
        with pytest.raises(MeshError, match=message):
            load_mesh(bad)
    with pytest.raises(SystemExit):
        main(["preview", "--category", "car", "--keypoints", "6", "--out", str(out)])
