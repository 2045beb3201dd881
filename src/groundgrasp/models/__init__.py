from .base import GroundingModel
from .etog import ETOG

__all__ = ["GroundingModel", "ETOG"]
