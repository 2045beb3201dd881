"""Image-text pairs for pretraining the mini CLIP, rendered from the project's own pybullet scenes.

Each scene is rendered once from one of three viewpoints (the synthetic RefCOCO camera, the
synthetic OCID-VLG camera and a top-down view like ETRG-B's heightmap) and kept in memory as an
RGB image and an object-label map. Texts are drawn afresh every epoch from what is known about
each object:

- a whole-scene caption ("a table with a red mug, a yellow banana and a blue cube");
- per object, a description true of it in any scene ("a red mug on the left", "the round
  green object"): contrasted against every object of the batch;
- per object, a referring expression unique in its own scene (the downstream templates,
  relations included): contrasted against the other objects of the same scene only, since
  "the mug to the left of the bowl" may fit an object in another scene too.

Scenes draw from `np.random.default_rng([PRETRAIN_STREAM, seed, index])`: a three-number seed
sequence, so no pretraining scene can be one of the downstream datasets' scenes, which draw from
`[seed, index]` (synthetic RefCOCO and OCID-VLG) or the simulator's own seeds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..data.generation import map_scenes
from ..sim.language import CELL_PHRASES, RELATIONS, Referent, grid_cell, unique_expressions
from ..sim.scene import Camera, TabletopWorld

PRETRAIN_STREAM = 7_310_241  # first element of every pretraining scene's seed sequence

# Viewpoints: the synthetic RefCOCO camera, the synthetic OCID-VLG camera (rendered at half its
# 640x480), and a top-down view of the grasping workspace (ETRG-B's heightmap covers 0.448 m).
VIEWS = {
    "res": Camera(320, 240),
    "ocid": Camera(320, 240, fov=45.0, eye=(0.0, -0.48, 0.72), near=0.1, far=2.0),
    "topdown": Camera(224, 224, fov=34.0, eye=(0.0, -0.001, 0.75), near=0.1, far=2.0),
}
MIN_VISIBLE_PIXELS = 40


@dataclass
class PretrainScene:
    """One rendered scene: RGB (H, W, 3) uint8, labels (H, W) uint8 (0 = background, i + 1 =
    object i) and what language can say about each object."""

    index: int
    view: str
    rgb: np.ndarray
    labels: np.ndarray
    referents: list[Referent]


def _render(job: tuple[int, int]) -> PretrainScene | None:
    seed, index = job
    import groundgrasp.data.generation as gen

    if gen._WORLD is None:  # one physics world per process, shared with the dataset generators
        gen._WORLD = TabletopWorld()
    world = gen._WORLD
    world.reset()
    rng = np.random.default_rng([PRETRAIN_STREAM, seed, index])
    view = list(VIEWS)[index % len(VIEWS)]
    cam = VIEWS[view]
    n_obj = int(rng.integers(3, 8))
    for _ in range(6):
        objects = world.new_scene(rng, n_obj)
        rgb, _depth, seg = world.render(cam)
        masks = [seg == o.body for o in objects]
        if all(m.sum() >= MIN_VISIBLE_PIXELS for m in masks):
            break
    else:
        return None
    labels = np.zeros(seg.shape, np.uint8)
    referents = []
    for i, (o, m) in enumerate(zip(objects, masks)):
        labels[m] = i + 1
        ys, xs = np.nonzero(m)
        cx, cy = float(xs.mean()), float(ys.mean())
        referents.append(Referent(i, o.item.name, o.colour, o.item.shape, (cx, cy), grid_cell(cx, cy, cam.width, cam.height)))
    return PretrainScene(index, view, rgb, labels, referents)


def render_pretraining_scenes(seed: int, start: int, count: int, workers: int = 2, progress: bool = True) -> list[PretrainScene]:
    """Scenes `start .. start + count - 1` of the pretraining stream of `seed` (occluded ones
    dropped); the same for any number of worker processes."""
    from ..sim.catalogue import CATALOGUE, cached_mesh_files

    for item in CATALOGUE:  # simplify and cache meshes once, before workers race for them
        if item.ycb_id:
            cached_mesh_files(item)
    jobs = [(seed, k) for k in range(start, start + count)]
    return [s for s in map_scenes(_render, jobs, workers, "pretraining scenes", progress) if s is not None]


def _article(word: str) -> str:
    return "an" if word[0] in "aeiou" else "a"


def object_description(r: Referent, rng: np.random.Generator) -> str:
    """A phrase true of this object whatever else is in the scene."""
    where = CELL_PHRASES[r.cell]
    forms = [
        f"{_article(r.colour)} {r.colour} {r.name}",
        f"{_article(r.colour)} {r.colour} {r.name} {where}",
        f"the {r.colour} {r.name}",
        f"a {r.name}",
        f"the {r.shape} {r.colour} object",
        f"{_article(r.colour)} {r.colour} object {where}",
        f"a photo of {_article(r.colour)} {r.colour} {r.name}",
    ]
    return forms[int(rng.integers(len(forms)))]


def scene_caption(scene: PretrainScene, rng: np.random.Generator) -> str:
    """'a table with a red mug, a yellow banana and a blue cube', objects in a random order."""
    order = rng.permutation(len(scene.referents))
    parts = [f"{_article(scene.referents[i].colour)} {scene.referents[i].colour} {scene.referents[i].name}" for i in order]
    listed = parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " and " + parts[-1]
    return f"a table with {listed}"


def referring_expression(r: Referent, scene: PretrainScene, rng: np.random.Generator) -> str | None:
    """One of the downstream templates that singles `r` out in its scene, or None."""
    exprs = unique_expressions(r, scene.referents)
    if not exprs:
        return None
    return exprs[int(rng.integers(len(exprs)))][0]


RELATION_WORDS = list(RELATIONS)  # "to the left of", "to the right of", "behind", "in front of"


def relation_pairs(scene: PretrainScene, present: set[int]) -> list[tuple[int, int, int]]:
    """(object index, landmark index, relation index into RELATION_WORDS) for every pair that the
    downstream relation template could name: the landmark unique by category in the scene and of
    another category than the object, both visible, and one relation holding (the four exclude
    each other; none holds within 12 px)."""
    refs = [r for r in scene.referents if r.index + 1 in present]
    names = [r.name for r in scene.referents]
    out = []
    for t in refs:
        for lm in refs:
            if lm.index == t.index or lm.name == t.name or names.count(lm.name) != 1:
                continue
            held = [k for k, rel in enumerate(RELATIONS.values()) if rel(t.centre, lm.centre)]
            if len(held) == 1:
                out.append((t.index, lm.index, held[0]))
    return out


def relation_texts(scene: PretrainScene, obj: int, landmark: int) -> list[str]:
    """The downstream template under each of the four relations: "the mug to the left of the
    bowl", "the mug to the right of the bowl", ...; they differ only in the relation words."""
    t, lm = scene.referents[obj], scene.referents[landmark]
    return [f"the {t.name} {word} the {lm.name}" for word in RELATION_WORDS]
