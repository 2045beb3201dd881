"""A Gradio demo: `python src/demo.py ckpt=<artifact or checkpoint> [more]`.

Upload an image (and a depth map for models that fuse depth) or pick a bundled synthetic
example, type one sentence per line, and see the mask overlay, the top grasp rectangles
(ETRG-A), ETRG-B's rotated affordance maps, each sentence's score and the time taken. Several
artifacts on one frozen CLIP share it (`AdapterSet`); a dropdown switches between them. Without
a model it starts anyway and says how to get one.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

HOW_TO_GET_A_MODEL = """### No model loaded

Start the demo with a trained model: `python src/demo.py ckpt=<artifact folder, hub id or .ckpt>`.
To make one on this machine (about 8 minutes on 2 cores):

```bash
python src/train.py experiment=quickstart_rgs        # ETRG-A (mask + grasps) on the synthetic OCID-VLG
python -m groundgrasp.hub export logs/rgs/runs/<run>/checkpoints/last.ckpt artifacts/quickstart_rgs
python src/demo.py ckpt=artifacts/quickstart_rgs
```
"""

EXAMPLE_SCENES = 3  # synthetic OCID-VLG scenes rendered once for the examples


def example_scenes(cache: Path) -> list[dict[str, Any]]:
    """A few synthetic OCID-VLG test scenes (RGB, depth, a sentence) rendered once with pybullet
    into `cache` (deterministic: seed 0), for the example buttons."""
    from .data.synthetic_ocid import generate_synthetic_ocid_vlg

    root = generate_synthetic_ocid_vlg(cache, scenes=EXAMPLE_SCENES, seed=0, workers=1, progress=False)
    seen, out = set(), []
    for split in ("test", "val", "train"):
        data = json.loads((root / "refer" / "multiple" / f"{split}_expressions.json").read_text())["data"]
        for item in data:
            seq, name = item["image_filename"].split(",")
            if (seq, name) in seen:
                continue
            seen.add((seq, name))
            out.append({"rgb": str(root / seq / "rgb" / name), "depth": str(root / seq / "depth" / name), "text": item["question"]})
    return out


class DemoModels:
    """The models shown: one AdapterSet when they share a CLIP, separate models otherwise."""

    def __init__(self, ckpts: list[str], names: list[str], weights: str | None = "auto", device: str = "cpu",
                 threshold: float = 0.35, top_k: int = 5, grasps_on_predicted_mask: bool | None = None):
        from .hub.loading import load_model
        from .hub.multi import AdapterSet

        self.threshold, self.top_k, self.grasps_on_predicted_mask = threshold, top_k, grasps_on_predicted_mask
        self.predictors: dict[str, Any] = {}  # one per model: its frame cache serves further questions
        self.models: dict[str, Any] = {}
        self.sources = dict(zip(names, ckpts))
        adapters = AdapterSet(weights=weights, device=device)
        for name, ckpt in zip(names, ckpts):
            try:
                adapters.add(name, ckpt)
                self.models[name] = adapters
            except Exception:  # noqa: BLE001  (a .ckpt, or another CLIP: a model of its own)
                self.models[name] = load_model(ckpt, weights=weights, device=device)

    def get(self, name: str):
        """The named model's Predictor (selecting its adapter, and BatchNorm statistics, in a set)."""
        from .inference import Predictor

        holder = self.models[name]
        model = holder.use(name) if hasattr(holder, "use") else holder
        if name not in self.predictors:
            self.predictors[name] = Predictor(model, threshold=self.threshold, top_k=self.top_k,
                                              grasps_on_predicted_mask=self.grasps_on_predicted_mask)
        return self.predictors[name]


def run_model(predictor, rgb: np.ndarray, text: str, depth: Any):
    """(overlay RGB, affordance panels, JSON-able result) for one image and its sentences."""
    from .inference import overlay_picture

    sentences = [s.strip() for s in (text or "").splitlines() if s.strip()]
    if not sentences:
        raise ValueError("type at least one sentence (one per line)")
    if rgb is None:
        raise ValueError("upload an image or pick an example")
    start = time.perf_counter()
    preds = predictor(rgb, sentences, depth)
    took = time.perf_counter() - start
    panels = []
    for p in preds:
        if p.affordance is not None:
            for r, angle in enumerate(p.affordance_angles):
                heat = cv2.applyColorMap((p.affordance[r].clip(0, 1) * 255).astype(np.uint8), cv2.COLORMAP_JET)
                panels.append((cv2.cvtColor(heat, cv2.COLOR_BGR2RGB), f"{p.text}: closing axis {angle:.0f} deg"))
    result = {"model_task": predictor.model.task, "time_ms": round(1000 * took, 1), "predictions": [p.to_dict() for p in preds]}
    return overlay_picture(rgb, preds), panels, result


def build_demo(models: DemoModels | None, examples: list[dict[str, Any]]):
    import gradio as gr

    from .inference import load_depth

    with gr.Blocks(title="groundgrasp") as demo:
        gr.Markdown("# groundgrasp: language-guided grounding and grasping on a frozen CLIP")
        if models is None or not models.models:
            gr.Markdown(HOW_TO_GET_A_MODEL, elem_id="no-model")
            return demo
        names = list(models.models)
        with gr.Row():
            with gr.Column():
                model_name = gr.Dropdown(names, value=names[0], label="model", elem_id="model")
                image = gr.Image(type="numpy", label="image (RGB)", elem_id="image")
                depth = gr.File(label="depth map (16-bit PNG in millimetres; models with depth)", type="filepath", elem_id="depth")
                text = gr.Textbox(label="sentences, one per line", lines=3, value="the red mug", elem_id="text")
                submit = gr.Button("Ground and grasp", variant="primary", elem_id="submit")
            with gr.Column():
                overlay = gr.Image(label="mask and grasps", type="numpy", elem_id="overlay", interactive=False)
                status = gr.Markdown(elem_id="status")
                result = gr.Code(label="result (JSON)", language="json", elem_id="result")
                affordance = gr.Gallery(label="ETRG-B: affordance per closing axis", elem_id="affordance", columns=3)
        if examples:
            gr.Examples([[e["rgb"], e["depth"], e["text"]] for e in examples], inputs=[image, depth, text],
                        label="synthetic OCID-VLG examples (rendered here)")

        def answer(name, rgb, depth_file, sentences):
            predictor = models.get(name)
            try:
                d = None
                if depth_file is not None and rgb is not None:
                    d = load_depth(depth_file, rgb.shape[:2])
                pic, panels, res = run_model(predictor, rgb, sentences, d)
            except Exception as e:  # noqa: BLE001  shown to the user, not a crash
                return None, f"**Error:** {e}", json.dumps({"error": str(e)}), []
            scores = ", ".join(f"{p['text']!r}: {p['score']:.2f}" for p in res["predictions"])
            return pic, f"{res['time_ms']:.0f} ms on {res['model_task']} ({scores})", json.dumps(res, indent=2), panels

        submit.click(answer, inputs=[model_name, image, depth, text], outputs=[overlay, status, result, affordance],
                     concurrency_limit=1)  # one forward at a time: the shared CLIP's statistics are swapped per model
    return demo
