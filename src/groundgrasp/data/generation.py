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
from pathlib import Path
from typing import Any

from tqdm import tqdm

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
