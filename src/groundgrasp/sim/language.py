"""Referring expressions from templates, kept only when exactly one object in the scene fits.

Attributes: colour, shape, category, absolute position (a 3x3 grid of the view) and position
relative to another object that is itself unique by category.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

CELLS = [["upper left", "top", "upper right"], ["left", "middle", "right"], ["lower left", "bottom", "lower right"]]
CELL_PHRASES = {
    "upper left": "in the upper left", "top": "at the top", "upper right": "in the upper right",
    "left": "on the left", "middle": "in the middle", "right": "on the right",
    "lower left": "in the lower left", "bottom": "at the bottom", "lower right": "in the lower right",
}
RELATIONS = {
    "to the left of": lambda a, b: a[0] < b[0] - 12 and abs(a[0] - b[0]) > abs(a[1] - b[1]),
    "to the right of": lambda a, b: a[0] > b[0] + 12 and abs(a[0] - b[0]) > abs(a[1] - b[1]),
    "behind": lambda a, b: a[1] < b[1] - 12 and abs(a[1] - b[1]) > abs(a[0] - b[0]),
    "in front of": lambda a, b: a[1] > b[1] + 12 and abs(a[1] - b[1]) > abs(a[0] - b[0]),
}


@dataclass(frozen=True)
class Referent:
    """What language can say about one object: its attributes and where it appears."""

    index: int
    name: str
    colour: str
    shape: str
    centre: tuple[float, float]  # in view coordinates (pixels, x right, y down / away)
    cell: str


def grid_cell(x: float, y: float, width: float, height: float) -> str:
    col = min(2, max(0, int(3 * x / width)))
    row = min(2, max(0, int(3 * y / height)))
    return CELLS[row][col]


Template = tuple[str, Callable[[Referent], bool], str]  # (text, predicate, kind)


def candidate_expressions(target: Referent, scene: list[Referent]) -> list[Template]:
    t = target
    where = CELL_PHRASES[t.cell]
    out: list[Template] = [
        (f"the {t.name}", lambda o: o.name == t.name, "category"),
        (f"{t.colour} {t.name}", lambda o: o.name == t.name and o.colour == t.colour, "colour"),
        (f"the {t.colour} object", lambda o: o.colour == t.colour, "colour"),
        (f"the {t.shape} {t.colour} thing", lambda o: o.shape == t.shape and o.colour == t.colour, "shape"),
        (f"the {t.shape} object", lambda o: o.shape == t.shape, "shape"),
        (f"the {t.name} {where}", lambda o: o.name == t.name and o.cell == t.cell, "absolute"),
        (f"{t.colour} {t.name} {where}", lambda o: o.name == t.name and o.colour == t.colour and o.cell == t.cell, "absolute"),
        (f"the {t.colour} object {where}", lambda o: o.colour == t.colour and o.cell == t.cell, "absolute"),
    ]
    names = [o.name for o in scene]
    for landmark in scene:
        if landmark.index == t.index or names.count(landmark.name) != 1 or landmark.name == t.name:
            continue
        for word, rel in RELATIONS.items():
            if rel(t.centre, landmark.centre):
                lm = landmark

                def pred(o, word=word, lm=lm, rel=rel):
                    return o.name == t.name and o.index != lm.index and rel(o.centre, lm.centre)

                out.append((f"the {t.name} {word} the {lm.name}", pred, "relative"))
    return out


def unique_expressions(target: Referent, scene: list[Referent]) -> list[tuple[str, str]]:
    """(sentence, kind) pairs that single out `target` among `scene`."""
    keep = []
    for text, pred, kind in candidate_expressions(target, scene):
        matches = [o.index for o in scene if pred(o)]
        if matches == [target.index]:
            keep.append((text, kind))
    return keep


def choose_expressions(target: Referent, scene: list[Referent], rng: np.random.Generator, k: int = 3) -> list[tuple[str, str]]:
    """Up to `k` unique expressions, favouring the spatial ones so that they are learnt too."""
    exprs = unique_expressions(target, scene)
    if len(exprs) <= k:
        return exprs
    weights = np.array([2.0 if kind in ("absolute", "relative") else 1.0 for _, kind in exprs])
    idx = rng.choice(len(exprs), size=k, replace=False, p=weights / weights.sum())
    return [exprs[i] for i in sorted(idx)]
