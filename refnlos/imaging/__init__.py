"""NLOS imaging of flatland captures (REFERENCE §5).

Consumes a :class:`refnlos.capture.Capture` (NumPy; from the engine, a tal file or anywhere else)
and never imports the light-transport engine (the Dr.Jit backend comes from
:mod:`refnlos.runtime`).

- :func:`reconstruct`: Flatland's backprojection cameras (``confocal``, ``time-gated``,
  ``steady-state``) with the filters ``none``, ``phasor``, ``laplacian``, ``log``; Dr.Jit kernels
  on CPU (LLVM) or GPU (CUDA), see :mod:`refnlos.imaging.backprojection` and
  :mod:`refnlos.imaging.pipeline`.
- :func:`reconstruct_video`: time-gated frames for a list of gate times (one kernel launch).
- :func:`progressive`: reconstruct the running estimate of a stream of capture batches.
- Wave-based solvers for planar relay walls: :func:`reconstruct_rsd` (phasor-field RSD),
  :func:`reconstruct_fk` (f-k migration), :func:`reconstruct_lct` (light-cone transform).

This module only re-exports.
"""
from refnlos.imaging import filters  # noqa: F401
from refnlos.imaging.fk import reconstruct_fk  # noqa: F401
from refnlos.imaging.lct import reconstruct_lct  # noqa: F401
from refnlos.imaging.pipeline import (BYTES_PER_H_ENTRY, BYTES_PER_VOXEL, CAMERAS,  # noqa: F401
                                      FILTERS, ReconstructionMemoryError, ReconstructionWarning,
                                      check_capture, check_memory, progressive, reconstruct,
                                      reconstruct_video)
from refnlos.imaging.reconstruction import Reconstruction, VideoReconstruction, voxel_grid  # noqa: F401
from refnlos.imaging.rsd import reconstruct_rsd  # noqa: F401

__all__ = ["reconstruct", "reconstruct_video", "progressive", "Reconstruction",
           "ReconstructionWarning", "ReconstructionMemoryError", "check_capture", "check_memory",
           "VideoReconstruction", "voxel_grid", "filters", "CAMERAS", "FILTERS",
           "reconstruct_rsd", "reconstruct_fk", "reconstruct_lct"]
