from .base import GroundingModel
from .etog import ETOG
from .etrg import ETRGA
from .etrgb import ETRGB

__all__ = ["GroundingModel", "ETOG", "ETRGA", "ETRGB"]
