"""File input/output.

- :mod:`refnlos.io.hdf5`: captures in tal's HDF5 format (``write_capture``, ``read_capture``,
  ``CaptureFileError``).
- :mod:`refnlos.io.images`: reconstructions as lossless ``.npy`` / ``.npz`` / ``.h5`` files and
  ``.png`` pictures, phase pictures, ``.gif`` / ``.mp4`` videos.

Every writer is atomic (``path + ".tmp"`` then rename). Submodules are imported on use, so
``import refnlos.io`` is cheap.
"""
