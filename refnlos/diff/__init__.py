"""Differentiable bounce-3 transients (issue #33, first slice): :mod:`refnlos.diff`.

A separate, loop-free Dr.Jit AD model of the third bounce of a ``single`` capture, with the
Gaussian laser/sensor pulse inside the model, so that H is smooth in the scene parameters:

>>> from refnlos import diff
>>> from refnlos.scene import load_scene
>>> scene = load_scene("Rotated segment")
>>> theta = diff.parameters(scene)                # p0, p1 of objects[0] and its albedo
>>> H = diff.transient(scene, theta)              # Dr.Jit Float64, (n_spads · n_bins,)
>>> J = diff.jacobian(scene, theta)               # NumPy (n_spads, n_bins, n_free)
>>> fit = diff.fit(H_measured, scene, free=theta.paths)

See docs/diff.md.
"""
from .model import (DEFAULT_FREE, FitResult, Parameters, fit, jacobian, parameters, theta_array,
                    transient, transient_numpy, value_and_grad)

__all__ = ["DEFAULT_FREE", "FitResult", "Parameters", "fit", "jacobian", "parameters", "theta_array",
           "transient", "transient_numpy", "value_and_grad"]
