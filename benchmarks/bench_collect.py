"""Grasp collection throughput (1 and 2 processes), memory over 1,000 episodes, oracle success.

Throughput is in grasp attempts (= episodes) per second with the random exploration policy
(`RandomTargetPolicy`), everything included (scene resets, rendering, instructions, writing
compressed shards); "per process" counts the time spent inside the collection chunks, "wall"
also counts starting the worker processes. Medians of `--runs` runs.

    nice python benchmarks/bench_collect.py --out benchmarks/results/collect_throughput.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from groundgrasp.sim.collect import (  # noqa: E402
    EpisodeWriter,
    RandomTargetPolicy,
    collect,
    run_episodes,
)
from groundgrasp.sim.grasping import GraspEnv  # noqa: E402


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def throughput(workers: int, episodes: int, runs: int, chunk: int) -> dict:
    per_process, wall = [], []
    for run in range(runs):
        with tempfile.TemporaryDirectory() as tmp:
            s = collect(Path(tmp) / "ds", episodes, workers=workers, seed=run, chunk_episodes=chunk)
        by_pid: dict[int, list[float]] = {}
        for c in s["chunks"]:
            by_pid.setdefault(c["pid"], [0, 0.0])
            by_pid[c["pid"]][0] += c["episodes"]
            by_pid[c["pid"]][1] += c["seconds"]
        per_process.append(statistics.mean(n / t for n, t in by_pid.values()))
        wall.append(s["episodes"] / s["seconds"])
        print(
            f"{workers} process(es), run {run}: {per_process[-1]:.2f}/s per process, "
            f"{wall[-1]:.2f}/s wall, success rate {s['successes'] / s['episodes']:.2f}",
            flush=True,
        )
    return {
        "workers": workers,
        "episodes_per_run": episodes,
        "runs": runs,
        "per_process_attempts_per_s": per_process,
        "wall_attempts_per_s": wall,
        "median_per_process_attempts_per_s": statistics.median(per_process),
        "median_wall_attempts_per_s": statistics.median(wall),
    }


def memory(episodes: int, chunk: int, every: int = 100) -> dict:
    """RSS every `every` episodes of one process collecting as a worker does (a fresh seeded
    world per chunk of `chunk` episodes), with per-call times of reset and step."""
    env, policy = GraspEnv(), RandomTargetPolicy()
    times = {"reset": [], "step": []}
    for name in times:
        fn = getattr(env, name)

        def timed(*a, _fn=fn, _name=name, **k):
            t = time.perf_counter()
            out = _fn(*a, **k)
            times[_name].append(time.perf_counter() - t)
            return out

        setattr(env, name, timed)
    samples, done = [], 0
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(episodes // chunk):
            writer = EpisodeWriter(tmp, f"c{k:05d}", 32)
            for e in run_episodes(env, policy, chunk, seed=[0, k]):
                writer.add(e)
                done += 1
                if done % every == 0:
                    samples.append({"episodes": done, "rss_mb": round(rss_mb(), 1)})
            writer.close()
    seconds = time.perf_counter() - start
    env.close()
    rss = [s["rss_mb"] for s in samples]
    return {
        "episodes": done,
        "seconds": seconds,
        "attempts_per_s": done / seconds,
        "rss_every_100": samples,
        "growth_mb_first_to_last": round(rss[-1] - rss[0], 1),
        "growth_mb_per_1000_episodes": round((rss[-1] - rss[0]) / (done - every) * 1000, 1),
        "median_step_ms": 1000 * statistics.median(times["step"]),
        "median_reset_ms": 1000 * statistics.median(times["reset"]),
        "resets": len(times["reset"]),
    }


def oracle(scenes: int) -> dict:
    """Oracle grasps of a random graspable target per seeded scene, free and snapped angle."""
    env, rng = GraspEnv(), np.random.default_rng(0)
    ok = {"free": 0, "snapped_6": 0}
    for s in range(scenes):
        obs = env.reset(seed=1000 + s)
        target = int(rng.choice([i for i, o in enumerate(obs.objects) if o.graspable]))
        r = env.step(env.oracle_grasp(target))
        ok["free"] += r.success and r.lifted == target
        env.reset(seed=1000 + s)
        r = env.step(env.oracle_grasp(target, snap_rotations=6))
        ok["snapped_6"] += r.success and r.lifted == target
    env.close()
    return {"scenes": scenes, **{f"success_{k}": v / scenes for k, v in ok.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=150, help="episodes per process per run")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=50, help="episodes per collection chunk")
    ap.add_argument("--memory-episodes", type=int, default=1000)
    ap.add_argument("--oracle-scenes", type=int, default=100)
    ap.add_argument("--out", default="benchmarks/results/collect_throughput.json")
    args = ap.parse_args()

    load_before = os.getloadavg()
    one = throughput(1, args.episodes, args.runs, args.chunk)
    two = throughput(2, 2 * args.episodes, args.runs, args.chunk)
    mem = memory(args.memory_episodes, args.chunk)
    print(f"memory: {mem['growth_mb_first_to_last']} MB growth over {mem['episodes']} episodes")
    orc = oracle(args.oracle_scenes) if args.oracle_scenes else None
    load_after = os.getloadavg()
    result = {
        "machine": {
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "load_average_before": [round(v, 2) for v in load_before],
            "load_average_after": [round(v, 2) for v in load_after],
            "note": "other processes on the machine show in the load averages; with 2 cores, "
            "2-process scaling is bounded by whatever else runs.",
        },
        "policy": "RandomTargetPolicy(oracle_prob=0.25)",
        "target_attempts_per_s_per_process": 8,
        "one_process": one,
        "two_processes": two,
        # Wall: with the workers' start-up; in workers: the sum of the processes' own rates.
        "scaling_2_vs_1_wall": two["median_wall_attempts_per_s"]
        / one["median_wall_attempts_per_s"],
        "scaling_2_vs_1_in_workers": 2
        * two["median_per_process_attempts_per_s"]
        / one["median_per_process_attempts_per_s"],
        "memory_one_process": mem,
        "oracle": orc,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "memory_one_process"}, indent=2))


if __name__ == "__main__":
    main()
