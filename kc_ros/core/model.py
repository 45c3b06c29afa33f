"""
The model API: load, validate, describe and calibrate a multibody model.

A model (DESIGN.md, Model file) lists measured markers, fixed ground points,
unmeasured points (joint centres), links of constant length, rigid bodies
(clusters whose pairwise distances are constant), angle coordinates and the
drivers of the KC baseline. The loaded `Model` is immutable; a stream's
state lives in a `Pipeline`.

This module gathers the names of the modules that implement it:

* `kc_ros.core.multibody`: the `Model` class;
* `kc_ros.core.model_file`: reading and validating a model file (`load_model`,
  `model_from_dict`) and writing one (`save_model`, `model_dict`), with the checks of
  `kc_ros.core.model_checks` (structure, bounds, lengths that can be realised) and
  `kc_ros.core.model_motion` (motion possible, determined by the markers, not singular);
* `kc_ros.core.calibration`: the open lengths and body shapes from marker frames
  (`calibrate`);
* `kc_ros.core.raw_points`: points and coordinates from raw markers (`point_table`,
  `fill_from_shapes`, `raw_coordinates`).
"""

from kc_ros.core.calibration import calibrate
from kc_ros.core.model_file import load_model, model_dict, model_from_dict, save_model
from kc_ros.core.multibody import Model
from kc_ros.core.raw_points import fill_from_shapes, point_table, raw_coordinates

__all__ = ['Model', 'calibrate', 'fill_from_shapes', 'load_model', 'model_dict',
           'model_from_dict', 'point_table', 'raw_coordinates', 'save_model']
