"""torch.hub entry points:

    model = torch.hub.load("<owner>/groundgrasp", "from_pretrained", "artifacts/etog_r50", weights="openai")
    model = torch.hub.load("<owner>/groundgrasp", "create_model", "rgs", "r50", weights="openai")
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "src"))

dependencies = ["torch", "torchvision", "open_clip", "safetensors", "huggingface_hub", "cv2"]

from groundgrasp.factory import create_model  # noqa: E402, F401
from groundgrasp.hub.artifact import from_pretrained  # noqa: E402, F401
