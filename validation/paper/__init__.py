"""Reproduce the experiments of *Looking Around Flatland* (Peña, Gutierrez, Marco) from their own
configurations.

``python3 -m refnlos paper [--figure fig6] -o docs/paper [--samples-scale S]`` calls :func:`main`.

For every Flatland JSON configuration of Figs. 4–12 (``data/flatland/article_scenes``), the scene is
loaded with :func:`refnlos.load_scene`, rendered with exactly its capture block (sample count,
bounces, capture method, Δt, N_t; estimator: the loader's default ``auto``, see below) and
reconstructed with exactly its reconstruction block (camera, filter, λ, σ, 910 × 512 grid, gate
time). Two supplementary experiments follow the paper's supplement: Fig. 13 (sensor noise on the
Bunny) and Fig. 14 (exhaustive capture vs single-point illumination of the Bunny).

Each figure writes, under ``output/<fig>/``: ``<fig>.png`` (the reconstructions laid out like the
paper's figure), ``<fig>_setup.png`` (the geometry and H of every distinct capture),
``<fig>.npz`` (float32 reconstructions, x/y voxel centres and the H of every distinct capture; not
committed, reproducible by the command), and the figure's quantitative checks. ``output/README.md``
is the gallery; ``output/metrics.json`` the numbers.

Estimator. Flatland's own estimator is the *vicinity* estimator (a path vertex within r = 3.5 mm
of a SPAD deposits into it). The Flatland JSON loader selects refnlos's default ``auto``
estimator: the third bounce by deterministic quadrature (no variance) and every other order by
``connect`` (every hidden-scene vertex connected to every SPAD, unbiased); they agree with the
vicinity estimator in expectation up to its O(r) bias (tests/transport) at far less variance for
the same sample count, so the gallery uses them.

Quantitative checks. Every figure has one or more :class:`Check` with a threshold derived from
the physics of the experiment (stated in ``Check.rule``); the helpers ``band_energy_fraction``,
``localisation_gain``, ``facet_modulation``, ``segment_visibility`` etc. are plain functions on
arrays so that tests/validation/test_paper.py can evaluate them at reduced sample counts.

The package is split by concern: :mod:`.specs` (figure specifications), :mod:`.metrics`
(geometry helpers and image metrics), :mod:`.runner` (running a figure), :mod:`.checks` (the
quantitative checks), :mod:`.report` (pictures, gallery, metrics.json, :func:`main`). This
module only re-exports.
"""
from .specs import (  # noqa: F401
    DATA_DIR,
    ARTICLE_DIR,
    EXHAUSTIVE_SAMPLES_PER_SPOT,
    NOISE_JITTER_PS,
    NOISE_LEVELS,
    BAND_M,
    RAYLEIGH_CONTRAST,
    PanelSpec,
    FigureSpec,
    _p,
    FIGURES)
from .metrics import (  # noqa: F401
    scene_segments,
    distance_map,
    band_energy_fraction,
    localisation_gain,
    profile_across,
    line_sharpness,
    segment_visibility,
    segment_uniformity,
    normal_hits_aperture,
    facet_modulation,
    profile_peaks,
    box_mask,
    mirror_points,
    legs_blocked,
    sample_segments,
    specular_paths,
    relative_field_error,
    BUNNY_EAR_BOX,
    BUNNY_HEAD_BOX,
    bunny_feature_contrast)
from .runner import (  # noqa: F401
    HOLDS,
    REFUTED,
    DISPLAY,
    NOISE_SEEDS,
    NOISE_K,
    NOISE_FIGURES,
    Check,
    PanelResult,
    FigureResult,
    _config_dict,
    _capture_key,
    scaled,
    Runner,
    _run_standard,
    FIG8_MIRROR_ANGLE_DEG,
    FIG8_MIRROR_X_M,
    fig8_mirror_segment,
    fig8_mirror_scene,
    _run_fig8,
    _run_fig13,
    _run_fig14)
from .checks import (  # noqa: F401
    _dist,
    display_contrast,
    checks_fig4,
    checks_fig5,
    checks_fig6,
    checks_fig7,
    checks_fig8,
    checks_fig9,
    _uniformity_checks,
    checks_fig10,
    checks_fig11,
    checks_fig12,
    checks_fig13,
    checks_fig14,
    CHECKS,
    RUNNERS,
    run_figure)
from .report import (  # noqa: F401
    _fig,
    write_figure_png,
    write_setup_png,
    write_npz,
    _fmt_params,
    figure_markdown,
    _jsonable,
    FINDINGS,
    FINDINGS_FROM_NUMBERS,
    findings_markdown,
    count_states,
    noise_margins,
    DIFFERENCES,
    write_readme,
    main)
from refnlos.imaging.metrics import fwhm  # noqa: F401,E402
from ..analytic import laser_spot  # noqa: F401,E402

__all__ = ["main", "run_figure", "Runner", "FIGURES", "Check", "FigureResult", "write_figure_png",
           "write_setup_png", "write_npz", "display_contrast",
           "distance_map", "band_energy_fraction", "localisation_gain", "facet_modulation",
           "segment_visibility", "normal_hits_aperture", "profile_across", "fwhm",
           "profile_peaks", "relative_field_error", "bunny_feature_contrast", "scene_segments",
           "mirror_points", "legs_blocked", "sample_segments", "specular_paths", "line_sharpness",
           "laser_spot", "fig8_mirror_segment", "fig8_mirror_scene"]
