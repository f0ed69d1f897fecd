"""hpcepm: campaigns of athermal quasi-static elasto-plastic models (Rossi et al., arXiv:2204.10683)."""

__version__ = "0.1.0"
