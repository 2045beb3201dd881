"""groundgrasp: language-guided object grounding and robot grasping on a frozen CLIP."""

__version__ = "0.1.0"

__all__ = ["create_model", "model_from_config", "from_pretrained", "load_model", "AdapterSet", "__version__"]

_LAZY = {
    "create_model": "factory", "model_from_config": "factory",
    "from_pretrained": "hub.artifact", "load_model": "hub.loading", "AdapterSet": "hub.multi",
}


def __getattr__(name):
    # Lazy, so that light submodules (data generation, the simulator) do not import torch models.
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'groundgrasp' has no attribute {name!r}")
