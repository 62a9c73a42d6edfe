"""Matplotlib figures, headless (``matplotlib.figure.Figure`` with the Agg canvas; no pyplot).

- :mod:`refnlos.plot.scene`: ``plot_scene``, ``save_scene_png``.
- :mod:`refnlos.plot.capture`: ``plot_H``, ``plot_reconstruction``, ``save_H_png``,
  ``save_reconstruction_png``.
"""
