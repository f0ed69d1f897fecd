"""hpcepm: campaigns of athermal quasi-static elasto-plastic models (Rossi et al., arXiv:2204.10683)."""

from ._numba import configure as _configure_numba

_configure_numba()  # before any sub-package imports numba (hpcepm/_numba.py)

__version__ = "0.3.0"
