"""What the synthetic dataset generators share: worker pools, atomic publication, cache checks."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ..sim.language import Referent, grid_cell
from ..sim.scene import Camera, SceneObject, TabletopWorld

GENERATION_RECORD = "generation.json"  # the settings a cached dataset was made with


def check_cached_settings(root: Path, generator_version: int, **settings) -> None:
    """Refuse a cached synthetic dataset made with other settings instead of silently using it."""
    record = Path(root) / GENERATION_RECORD
    if not record.is_file():
        raise RuntimeError(f"{root} holds a synthetic dataset without {GENERATION_RECORD}; delete the folder to regenerate it")
    made = json.loads(record.read_text())
    settings = {"generator_version": generator_version, **settings}
    differ = {k: (made.get(k), v) for k, v in settings.items() if k in made and made[k] != v}
    if differ:
        details = ", ".join(f"{k}={old} (asked {new})" for k, (old, new) in differ.items())
        raise RuntimeError(f"{root} was generated with {details}; delete that folder to regenerate it, "
                           "or point data.root elsewhere")


def _spawn_can_import_main() -> bool:
    main_file = getattr(sys.modules.get("__main__"), "__file__", None)
    return main_file is None or os.path.exists(main_file)


def map_scenes(fn: Callable[[Any], Any], jobs: Sequence[Any], workers: int, desc: str, progress: bool) -> list[Any]:
    """`fn` over `jobs`, in order, on `workers` spawned processes (pybullet does not survive a fork)."""
    bar = dict(total=len(jobs), desc=desc, disable=not progress)
    if workers > 1 and not _spawn_can_import_main():
        workers = 1  # e.g. code piped to `python -`: spawned workers could not start, the pool would hang
    if workers > 1:
        # An executor, not a Pool: workers that die (e.g. a calling script without an
        # `if __name__ == "__main__":` guard, which spawn re-imports) raise instead of hanging.
        try:
            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
                return list(tqdm(pool.map(fn, jobs, chunksize=4), **bar))
        except BrokenProcessPool as e:
            raise RuntimeError(
                f"{desc}: its worker processes died. If you call this from a script, put the call under "
                "`if __name__ == \"__main__\":` (worker processes re-import the script), or generate with one "
                "process (data.synthetic.workers=1 / workers=1)"
            ) from e
    return [fn(j) for j in tqdm(jobs, **bar)]


@contextmanager
def staging_dir(root: Path) -> Iterator[Path]:
    """A fresh temporary sibling of `root` to generate into; removed if generation fails."""
    tmp = root.with_name(root.name + f".tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def publish(tmp: Path, root: Path, complete: Callable[[Path], bool], settings: dict[str, Any]) -> Path:
    """Record the settings and move the finished dataset into place in one rename, so that an
    interrupted generation never leaves a folder that looks complete."""
    (tmp / GENERATION_RECORD).write_text(json.dumps(settings, indent=2))
    if root.exists():  # another process finished first, or an older partial folder: keep the complete one
        if complete(root):
            shutil.rmtree(tmp, ignore_errors=True)
            return root
        shutil.rmtree(root)
    os.replace(tmp, root)
    return root


def scene_split(index: int, n: int) -> str:
    """Train / val / test for the scene at `index` of a fixed permutation of `n`: 70 / 10 / 20%."""
    frac = index / max(n, 1)
    return "train" if frac < 0.7 else "val" if frac < 0.8 else "test"


_WORLD: TabletopWorld | None = None  # one physics world per worker process, reused across scenes


@dataclass
class RenderedScene:
    rng: np.random.Generator  # the scene's own generator, for what the caller draws next
    objects: list[SceneObject]
    rgb: np.ndarray
    depth: np.ndarray
    seg: np.ndarray
    masks: list[np.ndarray]


def render_visible_scene(seed: int, index: int, min_objects: int, max_objects: int, cam: Camera,
                         min_visible_pixels: int, tries: int = 10) -> RenderedScene | None:
    """Drop and render scene `index` until every object shows at least `min_visible_pixels`;
    None if it stays occluded. Each scene draws from its own generator seeded by (seed, index), so
    a dataset is the same whatever the number of worker processes."""
    global _WORLD
    if _WORLD is None:
        _WORLD = TabletopWorld()
    _WORLD.reset()
    rng = np.random.default_rng([seed, index])
    n_obj = int(rng.integers(min_objects, max_objects + 1))
    for _attempt in range(tries):
        objects = _WORLD.new_scene(rng, n_obj)
        rgb, depth, seg = _WORLD.render(cam)
        masks = [(seg == o.body) for o in objects]
        if all(m.sum() >= min_visible_pixels for m in masks):
            return RenderedScene(rng, objects, rgb, depth, seg, masks)
    return None


def scene_referents(scene: RenderedScene, cam: Camera) -> list[Referent]:
    """What language can say about each object, from where its mask appears in the view."""
    out = []
    for i, (o, m) in enumerate(zip(scene.objects, scene.masks)):
        ys, xs = np.nonzero(m)
        cx, cy = float(xs.mean()), float(ys.mean())
        out.append(Referent(i, o.item.name, o.colour, o.item.shape, (cx, cy), grid_cell(cx, cy, cam.width, cam.height)))
    return out
