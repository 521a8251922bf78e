"""A synthetic world in KITTI's raw layout, for tests and demos without the real dataset.

``make_synthetic(out)`` renders procedural streets (road, sidewalks, facades, parked and moving
cars, poles, trees, sky) with the real 2011_09_26 calibration: RGB images for cameras 2 and 3, a
64-beam velodyne scan, the exact dense camera-z depth of every pixel, KITTI-like annotated GT and
split lists. Everything is numpy (no torch); see docs/synthetic.md.

Modules: ``calib`` (constants + files), ``scene`` (layout), ``raycast`` (sensors), ``shading``
(textures), ``fileio`` (atomic PNG/npy writing), ``generate`` (the tree), ``cli``.
"""

from .cli import DESCRIPTION, HELP, add_arguments, run
from .generate import SyntheticInfo, make_synthetic

__all__ = ["DESCRIPTION", "HELP", "SyntheticInfo", "add_arguments", "make_synthetic", "run"]
