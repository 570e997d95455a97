"""experiments/bench.py end to end on a few short workloads: every kind runs and the table's
ratios are computed against the same run's baseline and ceiling."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "experiments" / "bench.py"


@pytest.mark.slow
def test_bench_runs_the_loop_baseline_the_ceiling_and_a_trainer_workload(tmp_path):
    only = ["baseline/python-loop/1", "env-only/1", "paper-5x5/paper/1"]
    cmd = [sys.executable, str(SCRIPT), "--steps", "1200", "--repeats", "1", "--out", str(tmp_path), "--only", *only]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((tmp_path / "bench.json").read_text())
    rows = {r["name"]: r for r in report["workloads"]}
    assert set(only) <= set(rows)  # --only takes prefixes (env-only/1 also runs env-only/1024)
    for r in rows.values():
        assert r["steps_per_s"] > 0 and r["compile_s"] > 0 and r["peak_rss_mb"] > 0
        assert r["x_baseline"] == pytest.approx(r["steps_per_s"] / rows["baseline/python-loop/1"]["steps_per_s"])
    train = rows["paper-5x5/paper/1"]
    assert train["frac_env_ceiling"] == pytest.approx(train["steps_per_s"] / rows["env-only/1"]["steps_per_s"])
    assert train["updates"] == (1200 - 200) // 5  # prefill 200 steps, then one update per 5 steps
    assert list(tmp_path.iterdir()) == [tmp_path / "bench.json"]  # no temporary left behind
