"""refnlos: a reference framework for 2D (flatland) transient light transport and NLOS imaging.

Data flow: scene → light transport → capture (H) → noise → imaging → metrics / plots.
"""
__version__ = "0.1.0"
