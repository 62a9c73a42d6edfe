"""Constants of Flatland's download files (:mod:`refnlos.io.flatland_files`), standard library
only so that the command line's parser (:mod:`refnlos.io.flatland_cli`) can name them cheaply."""

#: κ: Flatland's raw H per path over refnlos's absolute H with Flatland's cos θ_s (REFERENCE
#: §10: measured by running Flatland headless beside refnlos on fig4 / fig6).
KAPPA_RANGE = (0.083, 0.092)
#: The middle of :data:`KAPPA_RANGE` (±5 %), the default of ``--kappa``.
KAPPA_NOMINAL = 0.0875
#: ``--scale``: whose numbers the output holds.
SCALES = ("flatland", "refnlos")
#: ``--kind`` of ``import-flatland``.
KINDS = ("auto", "signal", "reconstruction")

__all__ = ["KAPPA_RANGE", "KAPPA_NOMINAL", "SCALES", "KINDS"]
