"""The synthetic deformable world of minic3dm: categories on S^2, a rasteriser, datasets.

    import data_synth
    ds = data_synth.make_dataset("car", n=100, seed=0)      # a torch Dataset of sample dicts
    sample = ds[0]                                          # keys: data_synth.SAMPLE_KEYS
    car = data_synth.get_category("car")                    # template, deformations, keypoints

``python -m data_synth preview --category car --n 16 --out grid.png`` draws a preview grid
(``--mesh FILE`` instead: your own object, ``Category.from_mesh``).
This package does not import ``minic3dm``.
"""
from data_synth.cameras import CAMERA_MODELS, Camera, project
from data_synth.builtin import CATEGORIES, get_category
from data_synth.categories import ArticulatedPart, Category, sphere_mesh
from data_synth.dataset import DEFAULT_OPTIONS, SAMPLE_KEYS, DatasetFileError, SyntheticDataset, make_dataset
from data_synth.meshes import MeshError, load_mesh
from data_synth.render import render_batch
from data_synth.viewpoints import Viewpoint, view_rotation

__all__ = ["CAMERA_MODELS", "CATEGORIES", "DEFAULT_OPTIONS", "SAMPLE_KEYS", "ArticulatedPart", "Camera",
           "Category", "DatasetFileError", "MeshError", "SyntheticDataset", "Viewpoint", "get_category", "load_mesh",
           "make_dataset", "project", "render_batch", "sphere_mesh", "view_rotation"]
