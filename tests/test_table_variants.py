"""benchmarks/table_variants.py without training: a table whose seeds ran on two CPUs renders each
row's mean ± spread and says which run ran where; a table is never extended with runs of another
recipe."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
XEON = {"cpu_flags": ["avx2", "avx512f", "fma"], "cores": 2, "python": "3.11.7"}  # a table-level record (older files)
EPYC = {"cpu": "AMD EPYC", "cpu_flags": ["avx2", "fma"], "cores": 2}


def _run(seed: int, miou: float, oiou: float, machine: dict | None) -> dict:
    run = {"seed": seed, "wall_s": 100.0 + seed, "peak_rss_mb": 1500.0,
           "parameters": {"trainable": 1536961, "adapter": 930816},
           "test_metrics": {"splits": {"val": {"mIoU": miou, "oIoU": oiou}}}}
    if machine is not None:
        run["machine"] = machine
    return run


def _table(tmp_path: Path) -> Path:
    from importlib import util

    spec = util.spec_from_file_location("table_variants", ROOT / "benchmarks/table_variants.py")
    tv = util.module_from_spec(spec)
    spec.loader.exec_module(tv)
    runs = [_run(0, 0.362, 0.38, None), _run(1, 0.371, 0.39, None), _run(2, 0.380, 0.40, EPYC)]
    rows = {"paper": {"runs": runs, "summary": tv.summarise(runs, tv.TABLES["etog"][2])}}
    path = tmp_path / "table.json"
    path.write_text(json.dumps({"rows": rows, "table": "etog", "steps": 200, "experiment": "quickstart",
                                "extra": ["trainer.precision=32-true"], "machine": XEON}))
    return path


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "benchmarks/table_variants.py", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def test_render_gives_mean_spread_and_each_runs_machine(tmp_path):
    path = _table(tmp_path)
    proc = _cli("etog", "--render", "--out", str(path))
    assert proc.returncode == 0, proc.stderr
    md = path.with_suffix(".md").read_text()
    assert "| paper | 3 | 1,536,961 | 930,816 | 37.1 ± 0.9 | 39.0 ± 1.0 | 101 s | 1500 MB |" in md
    assert "CPU (avx2, avx512f, fma): paper/0, paper/1" in md  # the older runs: the table's machine
    assert "AMD EPYC (avx2, fma): paper/2" in md


def test_refuses_to_extend_a_table_of_another_recipe(tmp_path):
    path = _table(tmp_path)
    before = path.read_text()
    proc = _cli("etog", "--steps", "400", "--out", str(path), "--extra", "trainer.precision=32-true")
    assert proc.returncode != 0 and "holds runs of 200 steps" in proc.stderr
    proc = _cli("etog", "--steps", "200", "--out", str(path))  # the defaults add a warm-up override this table lacks
    assert proc.returncode != 0 and "holds runs with overrides" in proc.stderr
    proc = _cli("etog", "--variants", "paper,lora", "--out", str(path))
    assert proc.returncode != 0 and "unknown variants ['lora']" in proc.stderr
    assert path.read_text() == before  # nothing written


def test_committed_tables_are_the_default_recipes():
    """The bare command adds seeds to the committed tables, so their recipe must be the defaults:
    the ETOG table pins the 224 px it ran at when the quickstart moved to 160 px."""
    from importlib import util

    spec = util.spec_from_file_location("table_variants", ROOT / "benchmarks/table_variants.py")
    tv = util.module_from_spec(spec)
    spec.loader.exec_module(tv)
    for table, (experiment, extra, _metrics, steps) in tv.TABLES.items():
        committed = json.loads((ROOT / f"benchmarks/results/table_{table}_mini.json").read_text())
        assert (committed["experiment"], committed["extra"], committed["steps"]) == (experiment, extra, steps), table
    assert "backbone.image_size=224" in tv.TABLES["etog"][1]
