"""Mini CLIP weight files side by side: the pretraining's zero-shot check on the same held-out
scenes, and how far apart the text tower puts sentences that differ in one word group.

The zero-shot check is `groundgrasp.pretraining.loop.zero_shot_check` (colour, category, grid
cell, relation to each nameable landmark and referred object of each held-out object, from its
mask-pooled embedding) on the pretraining stream's scenes `--start` .. `--start + --count - 1`
(by default the shipped recipe's 240 held-out scenes, which no recipe of 2,400 training scenes
trained on).

The text figures are mean cosine similarities of the final sentence embeddings between sentences
that differ only in their position phrase ("the mug on the left" / "the mug on the right"), only
in the relation ("... to the left of the bowl" / "... behind the bowl"), only in colour, or only in
category. Near 1 means the frozen text tower hands the adapter nearly the same sentence.

    python benchmarks/mini_clip_zero_shot.py --weights shipped=bundled \\
        --weights position=/tmp/mini_clip_position.safetensors --out benchmarks/results/mini_clip_position_zero_shot.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import cpu_flags, cpu_model, write_json  # noqa: E402

NAMES = ["mug", "bowl", "banana", "cube"]
COLOURS = ["red", "blue", "green", "yellow"]
WHERE = ["on the left", "on the right", "at the top", "at the bottom"]
RELATIONS = ["to the left of the bowl", "to the right of the bowl", "behind the bowl", "in front of the bowl"]


def text_similarities(clip) -> dict[str, float]:
    from groundgrasp.pretraining.loop import encode_text

    def mean_pairwise(groups: list[list[str]]) -> float:
        sims = []
        for g in groups:
            e = encode_text(clip, g).float()
            m = (e @ e.T).numpy()
            sims += m[np.triu_indices(len(g), 1)].tolist()
        return round(float(np.mean(sims)), 4)

    with torch.no_grad():
        return {
            "position": mean_pairwise([[f"the {n} {w}" for w in WHERE] for n in NAMES]),
            "relation": mean_pairwise([[f"the {n} {r}" for r in RELATIONS] for n in ("mug", "banana", "cube")]),
            "colour": mean_pairwise([[f"the {c} {n}" for c in COLOURS] for n in NAMES]),
            "category": mean_pairwise([[f"the {n} {w}" for n in NAMES] for w in WHERE]),
        }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", action="append", required=True,
                    help="label=file (a mini CLIP safetensors file, 'bundled', or 'null' for random init); repeat to compare")
    ap.add_argument("--seed", type=int, default=0, help="the pretraining stream's seed")
    ap.add_argument("--start", type=int, default=2400)
    ap.add_argument("--count", type=int, default=240)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    from groundgrasp.backbones.frozen_clip import load_clip
    from groundgrasp.pretraining.loop import format_zero_shot, zero_shot_check
    from groundgrasp.pretraining.pairs import render_pretraining_scenes

    torch.set_num_threads(a.threads)
    pairs = [w.split("=", 1) for w in a.weights]
    if any(len(p) != 2 for p in pairs):
        ap.error("--weights takes label=file")
    scenes = render_pretraining_scenes(a.seed, a.start, a.count, workers=2, progress=False)
    result = {"machine": {"cpu": cpu_model(), "cpu_flags": cpu_flags()},
              "heldout": {"seed": a.seed, "indices": [a.start, a.start + a.count - 1], "scenes": len(scenes)},
              "text_pairs": {"position": WHERE, "relation": RELATIONS, "colour": COLOURS, "category": NAMES},
              "weights": {}}
    for label, path in pairs:
        clip, ident = load_clip("mini", None if path == "null" else path, 224, 17)
        clip.eval()
        z = zero_shot_check(clip, scenes)
        t = text_similarities(clip)
        result["weights"][label] = {"file": path, "sha256": ident.sha256, "zero_shot": z, "text_similarity": t}
        print(format_zero_shot(label, z))
        print(f"{label}: mean text cosine between sentences differing only in " + ", ".join(f"{k} {v:.3f}" for k, v in t.items()))
    if a.out:
        write_json(a.out, result)


if __name__ == "__main__":
    main()
