from .base import GroundingModel
from .etog import ETOG
from .etrg import ETRGA

__all__ = ["GroundingModel", "ETOG", "ETRGA"]
