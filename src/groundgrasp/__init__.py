"""groundgrasp: language-guided object grounding and robot grasping on a frozen CLIP."""

__version__ = "0.1.0"

__all__ = ["create_model", "model_from_config", "__version__"]


def __getattr__(name):
    # Lazy, so that light submodules (data generation, the simulator) do not import torch models.
    if name in ("create_model", "model_from_config"):
        from . import factory

        return getattr(factory, name)
    raise AttributeError(f"module 'groundgrasp' has no attribute {name!r}")
