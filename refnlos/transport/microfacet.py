"""The 2D microfacet tables of the rough materials; they live in :mod:`refnlos.materials.microfacet`
(re-exported here for the transport layer's older imports)."""
from ..materials.microfacet import *  # noqa: F401,F403
from ..materials.microfacet import N_G1, N_THETA_I, N_U, MicrofacetTables  # noqa: F401
