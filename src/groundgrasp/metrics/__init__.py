from .grasping import JacquardIndex
from .segmentation import ReferringSegmentationMetrics

__all__ = ["JacquardIndex", "ReferringSegmentationMetrics"]
