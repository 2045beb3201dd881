from .segmentation import ReferringSegmentationMetrics

__all__ = ["ReferringSegmentationMetrics"]
