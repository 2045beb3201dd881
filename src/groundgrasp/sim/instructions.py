"""Grasp instructions for `GraspEnv` scenes, kept only when they single out exactly one object.

The referring expressions are language.py's templates (colour, shape, category, absolute
position in a 3x3 grid of the heightmap, position relative to an object unique by category),
evaluated on referents built from the top-down segmentation: x = column (world +x), y = row
(the top of the image is the far side, so "behind" = towards the top). An instruction is a verb
and one such expression: "pick up the apple to the left of the bowl".

Evaluation scenarios (`GraspEnv.reset(scenario=...)`, built by `scenario_scene`) place three
identical instances of the target's category among distractors, so that only position can
tell the target apart.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .language import Referent, grid_cell, unique_expressions

if TYPE_CHECKING:
    from .grasping import GraspEnv, ObjectInfo, Observation

KINDS = ("category", "colour", "shape", "absolute", "relative")
SPATIAL = ("absolute", "relative")
VERBS = ("pick up", "grasp", "grab", "lift")
SCENARIO_KINDS = {
    "absolute-4": ("absolute", 4),
    "absolute-7": ("absolute", 7),
    "relative-7": ("relative", 7),
}
INSTANCES = 3  # identical copies of the target's category in a scenario scene


@dataclass(frozen=True)
class Instruction:
    """What a policy is told. `target` is the ground truth: for oracle policies and
    bookkeeping; a learned policy must only read `text`."""

    text: str
    kind: str
    target: int


def _check_kinds(kinds: Iterable[str] | None) -> tuple[str, ...]:
    if kinds is None:
        return KINDS
    kinds = (kinds,) if isinstance(kinds, str) else tuple(kinds)
    unknown = [k for k in kinds if k not in KINDS]
    if unknown or not kinds:
        raise ValueError(
            f"unknown instruction kinds {unknown or kinds!r}; expected some of {KINDS}"
        )
    return kinds


def _check_target(obs: Observation, target: int) -> int:
    n = len(obs.objects)
    if isinstance(target, bool) or not isinstance(target, int | np.integer) or not 0 <= target < n:
        raise ValueError(f"target must be an object index in 0..{n - 1}, got {target!r}")
    return int(target)


def referents(obs: Observation, objects: Sequence[ObjectInfo] | None = None) -> list[Referent]:
    """What language can say about each object of `obs` (default: `obs.objects`): its
    attributes, and its mask centroid in heightmap pixels (x = column, y = row) and grid cell.
    An object hidden from the camera is placed at its body position."""
    objects = obs.objects if objects is None else objects
    height, width = obs.seg.shape
    (x_min, _), (_, y_max) = obs.bounds
    out = []
    for i, o in enumerate(objects):
        rows, cols = np.nonzero(obs.seg == i)
        if len(rows):
            cx, cy = float(cols.mean()), float(rows.mean())
        else:
            cx = (o.position[0] - x_min) / obs.pixel_size - 0.5
            cy = (y_max - o.position[1]) / obs.pixel_size - 0.5
        out.append(
            Referent(i, o.name, o.colour, o.shape, (cx, cy), grid_cell(cx, cy, width, height))
        )
    return out


def expressions_for(
    obs: Observation, target: int, kinds: Iterable[str] | None = None
) -> list[tuple[str, str]]:
    """(referring expression, kind) pairs that fit object `target` and no other object of `obs`."""
    target = _check_target(obs, target)
    kinds = _check_kinds(kinds)
    refs = referents(obs)
    return [(text, kind) for text, kind in unique_expressions(refs[target], refs) if kind in kinds]


def as_instruction(expression: str, verb: str = VERBS[0]) -> str:
    """'pick up the red apple' from 'red apple'."""
    return f"{verb} {expression if expression.startswith('the ') else 'the ' + expression}"


def referring_expression(text: str) -> str:
    """The expression inside an instruction made by `as_instruction`: 'the red apple'."""
    for verb in VERBS:
        if text.startswith(verb + " "):
            return text[len(verb) + 1 :]
    raise ValueError(f"{text!r} does not start with one of the instruction verbs {VERBS}")


def instructions_for(
    obs: Observation,
    target: int,
    kinds: Iterable[str] | None = None,
    rng: np.random.Generator | None = None,
) -> list[tuple[str, str]]:
    """(instruction, kind) pairs that single out object `target`; the verb is random with
    `rng`, else "pick up"."""
    out = []
    for expression, kind in expressions_for(obs, target, kinds):
        verb = VERBS[int(rng.integers(len(VERBS)))] if rng is not None else VERBS[0]
        out.append((as_instruction(expression, verb), kind))
    return out


def _pick(options: list[tuple[str, str]], rng: np.random.Generator) -> tuple[str, str]:
    # Spatial sentences weigh double, so that position language is learnt too (as language.py).
    weights = np.array([2.0 if kind in SPATIAL else 1.0 for _, kind in options])
    return options[int(rng.choice(len(options), p=weights / weights.sum()))]


def sample_instruction(
    obs: Observation, target: int, rng: np.random.Generator, kinds: Iterable[str] | None = None
) -> Instruction | None:
    """A random instruction that singles out `target`, or None if none does."""
    options = instructions_for(obs, target, kinds, rng)
    if not options:
        return None
    text, kind = _pick(options, rng)
    return Instruction(text, kind, _check_target(obs, target))


def relabel(
    obs: Observation, lifted: int, original_kind: str, rng: np.random.Generator
) -> tuple[str, str] | None:
    """An instruction for the object actually lifted (index in `obs`, the view the grasp was
    chosen on): of `original_kind` if one singles it out, else of any kind; None if the
    object cannot be singled out."""
    (original_kind,) = _check_kinds([original_kind])
    same = instructions_for(obs, lifted, [original_kind], rng)
    if same:
        return same[int(rng.integers(len(same)))]
    options = instructions_for(obs, lifted, None, rng)
    return _pick(options, rng) if options else None


def scenario_scene(env: GraspEnv, scenario: str) -> Observation:
    """An evaluation scene in `env`: three identical instances (same category and colour) of a
    graspable target category and distractors of other categories, 4 or 7 objects in all, laid
    out again until one instance is singled out by an instruction of the scenario's kind
    (absolute position for "absolute-*", relative to another object for "relative-7"). The
    scene's task (target, instruction) is in `observation.task` and `env.task`."""
    from .grasping import Task

    if scenario not in SCENARIO_KINDS:
        raise ValueError(f"unknown scenario {scenario!r}; expected one of {tuple(SCENARIO_KINDS)}")
    kind, n_objects = SCENARIO_KINDS[scenario]
    rng = env.rng
    found: list[Task] = []
    drawn: list[tuple[str, str]] = []  # the (category, colour) of the instances last drawn

    def choose():
        items = env.available_items()
        targets = env.graspable_items()
        if not targets:
            raise RuntimeError("no graspable catalogue item is left for a scenario target")
        item = targets[int(rng.integers(len(targets)))]
        colour = item.colours[int(rng.integers(len(item.colours)))]
        others = [it for it in items if it.name != item.name]
        if not others:
            raise RuntimeError(
                f"scenario {scenario} needs distractors of another category than {item.name!r}"
            )
        drawn.append((item.name, colour))
        picks = [(item, colour)] * INSTANCES
        for _ in range(n_objects - INSTANCES):
            d = others[int(rng.integers(len(others)))]
            picks.append((d, d.colours[int(rng.integers(len(d.colours)))]))
        order = rng.permutation(len(picks))  # the instances anywhere in env.objects
        return [picks[i] for i in order]

    def accept(obs: Observation) -> bool:
        instances = [i for i, o in enumerate(obs.objects) if (o.name, o.colour) == drawn[-1]]
        candidates = [
            (i, opts) for i in instances if (opts := instructions_for(obs, i, [kind], rng))
        ]
        if not candidates:
            return False
        target, options = candidates[int(rng.integers(len(candidates)))]
        text, _ = options[int(rng.integers(len(options)))]
        found.append(Task(target, text, kind, scenario))
        return True

    obs = env.build_scene(choose, accept)
    env.task = obs.task = found[-1]
    return obs
