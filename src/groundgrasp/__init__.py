"""groundgrasp: language-guided object grounding and robot grasping on a frozen CLIP."""

__version__ = "0.1.0"

from .factory import create_model, model_from_config  # noqa: E402

__all__ = ["create_model", "model_from_config", "__version__"]
