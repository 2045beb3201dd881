"""ETRG-B (task=rga): self-supervised online collection in the simulator, replay, evaluation.

Training (`train_affordance`):
1. online rounds: collect episodes with the current policy (round 0: exploration, a random
   object at a random or its narrow-side rotation; later rounds: the model's argmax, with
   probability epsilon the exploration policy) on worker processes, relabel wrong-object grasps,
   then train on every episode collected so far for a number of steps;
2. replay: the Lightning trainer fits the model on all episodes for the recipe's epochs
   (AdamW, polynomial decay);
3. the simulator evaluation below, unless test_after_training=false.

Evaluation (`evaluate_scenarios`): the paper's three scenarios (Absolute with 4 objects,
Absolute with 7, Relative with 7; three identical instances of the target's category each) on
seeded cases, for the model, an oracle (ground-truth mask) and a random-object baseline, all on
the same scenes. Per scenario: success (the referred object was lifted), grounding (the grasp
point lies on the referred object) and any-lift rate.
"""

from __future__ import annotations

import functools
import json
import logging
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from omegaconf import DictConfig

from ..data.episodes import AffordanceEpisodes, collate, heightmap_inputs
from ..data.tokenizer import tokenize
from .module import parameter_groups
from .pace import rounds_left_message

log = logging.getLogger(__name__)
VALID_HEIGHT = 0.004  # m: grasp only where something stands above the table


# -- acting -------------------------------------------------------------------------------------
@torch.inference_mode()
def affordance_choice(model, obs, text: str, within: np.ndarray | None = None) -> dict[str, Any]:
    """The model's grasp for one observation and sentence: argmax over (rotation, pixel) of its
    affordance maps, restricted to pixels above the table (and to `within`, a boolean mask in
    the observation's frame, when given: the ground-truth-mask diagnostic); pixel in the
    observation's frame."""
    size = model.backbone.image_size
    image, depth = heightmap_inputs(obs.rgb, obs.height, size)
    tokens = tokenize(text, model.backbone.context_length)[None]
    depth_t = torch.from_numpy(depth)[None] if getattr(model, "use_depth", False) else None
    out = model(torch.from_numpy(image)[None], tokens, depth_t)
    # on an object and not at its rim: the jaws need something between them
    standing = obs.height > VALID_HEIGHT
    if within is not None:
        standing = standing & within
    valid = cv2.erode(standing.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    if not valid.any():
        valid = standing if standing.any() else obs.height > VALID_HEIGHT
    if valid.shape[0] != size:
        valid = cv2.resize(valid.astype(np.uint8), (size, size), interpolation=cv2.INTER_NEAREST) > 0
    if not valid.any():
        valid = np.ones((size, size), bool)
    choice = model.select_grasp(out, torch.from_numpy(valid))
    scale, n = obs.rgb.shape[0] / size, obs.rgb.shape[0]
    r, c = int(choice.row[0]), int(choice.col[0])
    row, col = min(int((r + 0.5) * scale), n - 1), min(int((c + 0.5) * scale), n - 1)
    if scale != 1 and not standing[row, col]:  # the cell's centre fell off the object's edge
        r0, c0 = int(r * scale), int(c * scale)
        block = standing[r0:int((r + 1) * scale) + 1, c0:int((c + 1) * scale) + 1]
        if block.any():
            dr, dc = np.argwhere(block)[0]
            row, col = r0 + int(dr), c0 + int(dc)
    return {"row": row, "col": col, "rotation": int(choice.rotation[0]), "score": float(choice.score[0]),
            "probs": torch.sigmoid(out.logits.float())[0].numpy()}


class ModelPolicy:
    """The learned policy (built inside each collection worker from an artifact folder): the
    model's argmax, or with probability `epsilon` the exploration policy."""

    def __init__(self, artifact: str, epsilon: float = 0.0, threads: int = 1, oracle_prob: float = 0.25):
        from ..hub.artifact import from_pretrained
        from ..sim.collect import RandomTargetPolicy

        torch.set_num_threads(threads)
        self.model = from_pretrained(artifact, weights="auto").eval()
        self.epsilon = float(epsilon)
        self.explore = RandomTargetPolicy(oracle_prob)

    def __call__(self, obs, instruction, env) -> tuple[int, int, int]:
        if self.epsilon > 0 and env.rng.random() < self.epsilon:
            return self.explore(obs, instruction, env)
        c = affordance_choice(self.model, obs, instruction.text)
        return c["row"], c["col"], c["rotation"]


def _exploration(oracle_prob: float):
    from ..sim.collect import RandomTargetPolicy

    return RandomTargetPolicy(oracle_prob)


# -- evaluating ---------------------------------------------------------------------------------
GIVEN_MASK = "model, target mask given"


def evaluate_scenarios(model, scenarios: list[str], cases: int, seed: int = 1000, baselines: bool = True,
                       pictures_dir: Path | None = None, pictures: int = 0, env_kwargs: dict | None = None,
                       progress: bool = False, given_mask: bool = False) -> dict[str, dict[str, dict[str, float]]]:
    """{policy: {scenario | "average": {success, grounding, category, lifted_any, cases}}} on the
    same seeded scenes for every policy (category: the grasp point lies on an object of the
    referred one's category; in the test scenarios one of its three identical instances, so
    grounding below category is the position words not read). `given_mask` adds the model with
    its argmax restricted to the referred object's ground-truth mask: where it grasps, with the
    grounding taken away."""
    from ..sim.collect import OraclePolicy, RandomTargetPolicy
    from ..sim.grasping import GraspEnv, rotation_angle
    from ..sim.instructions import Instruction
    from ..visualise import affordance_panel

    policies: dict[str, Any] = {}
    if model is not None:
        policies["model"] = None  # acts through affordance_choice (keeps its maps for pictures)
        if given_mask:
            policies[GIVEN_MASK] = None
    if baselines:
        policies["oracle"] = OraclePolicy()
        policies["random object"] = RandomTargetPolicy(oracle_prob=1.0)
    env = GraspEnv(**(env_kwargs or {}))
    tallies = {p: {s: np.zeros(4) for s in scenarios} for p in policies}
    saved = 0
    t0 = time.time()
    try:
        for scenario in scenarios:
            for case in range(cases):
                for name, policy in policies.items():
                    obs = env.reset(scenario=scenario, seed=[seed, case])
                    task = obs.task
                    if name in ("model", GIVEN_MASK):
                        choice = affordance_choice(model, obs, task.text,
                                                   within=obs.seg == task.target if name == GIVEN_MASK else None)
                        row, col, rot = choice["row"], choice["col"], choice["rotation"]
                    else:
                        row, col, rot = policy(obs, Instruction(task.text, task.kind, task.target), env)
                    result = env.step(env.pixel_grasp(row, col, rotation_angle(rot)))
                    on = int(obs.seg[row, col])
                    hit = [result.success and result.lifted == task.target, on == task.target, result.success,
                           on >= 0 and obs.objects[on].name == obs.objects[task.target].name]
                    tallies[name][scenario] += np.array(hit, dtype=float)
                    if name == "model" and pictures_dir is not None and saved < pictures and case < max(1, pictures // len(scenarios)):
                        outcome = f"lifted {result.lifted_name}" if result.success else result.reason
                        outcome += " (the target)" if hit[0] else ""
                        pic = affordance_panel(obs.rgb, choice["probs"], (row, col, rot), task.text, outcome,
                                               target_mask=obs.seg == task.target)
                        pictures_dir.mkdir(parents=True, exist_ok=True)
                        cv2.imwrite(str(pictures_dir / f"{scenario}_{case:04d}.png"), cv2.cvtColor(pic, cv2.COLOR_RGB2BGR))
                        saved += 1
                if progress and (case + 1) % 10 == 0:
                    print(f"  {scenario}: {case + 1}/{cases} cases ({time.time() - t0:.0f} s)", flush=True)
    finally:
        env.close()
    results: dict[str, dict[str, dict[str, float]]] = {}
    for name, per in tallies.items():
        results[name] = {s: {"success": v[0] / cases, "grounding": v[1] / cases, "lifted_any": v[2] / cases,
                             "category": v[3] / cases, "cases": cases} for s, v in per.items()}
        results[name]["average"] = {k: float(np.mean([results[name][s][k] for s in scenarios]))
                                    for k in ("success", "grounding", "category", "lifted_any")}
        results[name]["average"]["cases"] = cases * len(scenarios)
    return results


def format_scenario_table(results: dict[str, dict[str, dict[str, float]]]) -> str:
    scen = [s for s in next(iter(results.values())) if s != "average"] + ["average"]
    head = "| policy | " + " | ".join(f"{s} success / grounding" for s in scen) + " |"
    rows = [head, "|---|" + "---|" * len(scen)]
    for name, per in results.items():
        rows.append(f"| {name} | " + " | ".join(f"{100 * per[s]['success']:.1f} / {100 * per[s]['grounding']:.1f}" for s in scen) + " |")
    return "\n".join(rows)


def run_evaluation(model, cfg: DictConfig, out: Path) -> dict[str, Any]:
    ev = cfg.task.evaluation
    results = evaluate_scenarios(
        model, list(ev.scenarios), int(ev.cases), seed=int(ev.seed), baselines=bool(ev.baselines),
        pictures_dir=out / "pictures", pictures=int(ev.pictures), progress=True,
        given_mask=bool(ev.get("given_mask", False)),
    )
    table = format_scenario_table(results)
    print(table, flush=True)
    print("on average, grasps on an object of the referred category / lifting anything: "
          + "; ".join(f"{p} {100 * r['average']['category']:.1f} / {100 * r['average']['lifted_any']:.1f}%" for p, r in results.items()),
          flush=True)
    (out / "test_metrics.json").write_text(json.dumps({"scenarios": results, "cases": int(ev.cases), "seed": int(ev.seed)}, indent=2))
    return results


# -- training -----------------------------------------------------------------------------------
def _online_steps(module, roots: list[Path], cfg, steps: int, opt, generator: torch.Generator) -> float:
    ds = AffordanceEpisodes(roots, cfg.backbone.image_size, cfg.backbone.context_length,
                            lifted_region=bool(cfg.data.get("lifted_region", False)))
    model = module.model.train()
    batch_size = int(cfg.task.online.batch_size)
    losses = []
    for _ in range(steps):
        idx = torch.randint(len(ds), (batch_size,), generator=generator).tolist()
        batch = collate([ds[i] for i in idx])
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bool(cfg.task.online.bf16)):
            out = model(batch["image"], batch["tokens"], batch["depth"] if model.use_depth else None)
        loss = model.loss(out, batch)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite online loss {loss.item()}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    model.eval()
    return float(np.mean(losses)) if losses else float("nan")


def train_affordance(cfg: DictConfig) -> tuple[dict[str, float], dict[str, Any]]:
    import hydra
    import lightning as L

    from ..checkpoint import atomic_checkpoint_io
    from ..sim.collect import collect
    from .run import (
        _callbacks,
        _loggers,
        _metrics_to_floats,
        _prepare_run,
        build_module,
        write_run_record,
    )

    out = _prepare_run(cfg)
    module = build_module(cfg)
    if cfg.get("print_summary", True):
        print(module.model.format_parameter_summary(), flush=True)
    write_run_record(out, cfg, module)
    online = cfg.task.online
    roots = [Path(r) for r in (cfg.data.get("episodes") or [])]
    for r in roots:
        if not (r / "index").is_dir():
            raise FileNotFoundError(f"data.episodes: {r} is not a collected episode folder (no index/); collect with task=rga first")
    history = []
    if int(online.rounds) > 0:
        params = parameter_groups(module.model, float(online.lr), float(cfg.backbone.get("clip_lr_scale", 0.1)))
        opt = torch.optim.AdamW(params, lr=float(online.lr), weight_decay=float(cfg.task.optimizer.get("weight_decay", 0.0)))
        generator = torch.Generator().manual_seed(int(cfg.seed))
        policy_dir = out / "policy"
        eps = list(online.epsilon)
        for k in range(int(online.rounds)):
            t0 = time.time()
            epsilon = eps[0] + (eps[1] - eps[0]) * (k - 1) / max(int(online.rounds) - 2, 1) if k > 0 else 1.0
            if k == 0 or epsilon >= 1.0:
                factory = functools.partial(_exploration, float(online.oracle_prob))
            else:
                module.model.save_pretrained(policy_dir)
                factory = functools.partial(ModelPolicy, str(policy_dir), epsilon, 1, float(online.oracle_prob))
            root = out / "episodes" / f"round_{k:03d}"
            summary = collect(root, int(online.episodes_per_round), workers=int(online.workers), policy_factory=factory,
                              seed=int(cfg.seed) * 1000 + k, attempts_per_scene=int(online.attempts_per_scene),
                              twin_scenes=online.get("twin_scenes", 0.0), overwrite=True)
            roots.append(root)
            t1 = time.time()
            loss = _online_steps(module, roots, cfg, int(online.steps_per_round), opt, generator)
            rec = {"round": k, "epsilon": epsilon, "episodes": summary.get("episodes"), "target_success": summary.get("target_successes", 0) / max(summary.get("episodes", 1), 1),
                   "any_success": summary.get("successes", 0) / max(summary.get("episodes", 1), 1), "train_loss": loss,
                   "collect_s": t1 - t0, "train_s": time.time() - t1}
            history.append(rec)
            print(f"online round {k}: epsilon {epsilon:.2f}, {rec['episodes']} episodes, referred object lifted "
                  f"{100 * rec['target_success']:.1f}%, anything lifted {100 * rec['any_success']:.1f}%, loss {loss:.4f} "
                  f"({rec['collect_s']:.0f} s collecting, {rec['train_s']:.0f} s training)", flush=True)
            pace = rounds_left_message(k, int(online.rounds), rec["collect_s"] + rec["train_s"])
            if pace:
                print(pace, flush=True)
            (out / "online_history.json").write_text(json.dumps(history, indent=2))
    if not roots:
        raise ValueError("task=rga needs episodes: task.online.rounds > 0 (collect online) or data.episodes=[folders]")
    metrics: dict[str, Any] = {}
    trainer = None
    if int(cfg.trainer.get("max_epochs") or 0) > 0:
        # data=sim_episodes as composed, with this run's folders (collected online + data.episodes) to replay
        datamodule = hydra.utils.instantiate(cfg.data, episodes=[str(r) for r in roots], image_size=cfg.backbone.image_size,
                                             context_length=cfg.backbone.context_length, seed=int(cfg.seed))
        loggers = _loggers(cfg)
        callbacks = [c for c in _callbacks(cfg) if not isinstance(c, L.pytorch.callbacks.LearningRateMonitor) or loggers]
        callbacks = [c for c in callbacks if type(c).__name__ != "ValidationPictures"]
        trainer = hydra.utils.instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False,
                                          default_root_dir=str(out), plugins=[atomic_checkpoint_io()])
        trainer.fit(module, datamodule=datamodule)
        metrics.update(_metrics_to_floats(trainer.callback_metrics))
        best = trainer.checkpoint_callback.best_model_path if trainer.checkpoint_callback else ""
        if best:
            from ..hub.loading import load_model

            module.model = load_model(best, weights="auto")
    module.model.eval()
    module.model.save_pretrained(out / "artifact", metrics={"online": history})
    if cfg.get("test_after_training", True):
        results = run_evaluation(module.model, cfg, out)
        if trainer is not None and trainer.loggers:  # the evaluation pictures, to TensorBoard / wandb too
            from ..visualise import log_pictures

            files = sorted((out / "pictures").glob("*.png"))
            pics = [cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB) for f in files]
            log_pictures(trainer, "test/affordance", pics, [f.stem for f in files])
        metrics.update({f"test/{p}/{s}/{k}": v for p, per in results.items() for s, r in per.items() for k, v in r.items() if k != "cases"})
        artifact_metrics = {f"{p} ({s})": r for p, per in results.items() for s, r in per.items()}
        module.model.save_pretrained(out / "artifact", metrics={**artifact_metrics, "online": history})
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=float))
    return metrics, {"trainer": trainer, "module": module, "output_dir": out, "online": history}


def evaluate_affordance(cfg: DictConfig) -> tuple[dict[str, Any], dict[str, Any]]:
    from ..hub.loading import load_model
    from .run import _prepare_run

    out = _prepare_run(cfg)
    model = load_model(cfg.ckpt_path, weights="auto")  # the CLIP weights it records it was trained on
    if model.task != "rga":
        raise ValueError(f"ckpt_path={cfg.ckpt_path} holds a task={model.task} model; task=rga evaluates ETRG-B models")
    results = run_evaluation(model.eval(), cfg, out)
    return results, {"model": model, "output_dir": out}
