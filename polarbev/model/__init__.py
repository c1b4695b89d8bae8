"""The PolarBEV network and its parts."""

from polarbev.model.polarbev import PolarBEV

__all__ = ["PolarBEV"]
