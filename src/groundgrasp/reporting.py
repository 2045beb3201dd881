"""Result tables in the paper's layout."""

from __future__ import annotations


def format_res_table(results: dict[str, dict[str, float]]) -> str:
    """mIoU (and J@1 / J@Any where grasps were scored) per split, then oIoU and Prec@X, in percent."""
    splits = list(results)
    keys = {k for r in results.values() for k in r}
    cols = ["mIoU"] + [k for k in ("J@1", "J@Any") if k in keys] + ["oIoU"] + sorted(k for k in keys if k.startswith("Prec@"))
    width = max(8, *(len(s) for s in splits)) + 2
    lines = ["".join(f"{h:>{width}}" for h in ["metric", *splits])]
    for c in cols:
        lines.append("".join([f"{c:>{width}}"] + [f"{100 * results[s].get(c, float('nan')):>{width}.2f}" for s in splits]))
    return "\n".join(lines)
