"""Method comparison: study files, ground truth, metrics, method plug-ins, Dask execution,
results table and report (issue #15; docs/comparison/README.md).

>>> from refnlos.compare import load_study, run_study      # doctest: +SKIP
>>> summary = run_study(load_study("study.toml"), "out")   # doctest: +SKIP
"""
from .spec import Study, StudyError, load_study, parse_study
from .groundtruth import GroundTruth, ground_truth
from .metrics import ALL_METRICS, IMAGE_METRICS, detect, score, two_point_contrast
from .methods import BUILTIN_METHODS, VoxelGrid, resolve_method
from .external import flatland_weighting
from .execute import run_study
from .results import read_table

__all__ = ["Study", "StudyError", "load_study", "parse_study", "GroundTruth", "ground_truth",
           "ALL_METRICS", "IMAGE_METRICS", "detect", "score", "two_point_contrast",
           "BUILTIN_METHODS", "VoxelGrid", "resolve_method", "flatland_weighting", "run_study",
           "read_table"]
