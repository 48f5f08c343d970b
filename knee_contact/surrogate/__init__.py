"""Hertzian-form surrogate of the EF contact model: fields, fits, backend, files."""

from .fields import Kriging, PolyFourier, SurrogateError
from .files import load_surrogate
from .model import FAMILIES, FIELDS, BatchLoads, Domain, SurrogateContact, design_record

__all__ = ["FAMILIES", "FIELDS", "BatchLoads", "Domain", "Kriging", "PolyFourier", "SurrogateContact",
           "SurrogateError", "design_record", "load_surrogate"]
