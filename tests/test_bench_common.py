"""bench/common.py's helpers that need no GPU."""
import sys
from pathlib import Path

import torch

from bench.common import build_in_parallel

ROOT = Path(__file__).resolve().parent.parent


def test_build_in_parallel_runs_every_command_from_the_repository_root_and_returns_exit_codes(tmp_path, capsys):
    commands = [[sys.executable, "-c", f"import os, sys; open({str(tmp_path / f'{i}.txt')!r}, 'w').write("
                 f"os.getcwd() + ' ' + os.environ['TORCHINDUCTOR_AUTOTUNE_LOCAL_CACHE']); sys.exit({i})"]
                for i in range(4)]
    assert build_in_parallel(commands, workers=2, budget_s=60, what="four") == [0, 1, 2, 3]
    assert all((tmp_path / f"{i}.txt").read_text() == f"{ROOT} 0" for i in range(4))
    printed = capsys.readouterr().out
    assert "built four: 4 in 2 processes" in printed and "(3 with an error or out of time)" in printed


def test_build_in_parallel_kills_what_outlasts_its_budget_and_starts_nothing_after_it():
    sleep = [sys.executable, "-c", "import time; time.sleep(30)"]
    quick = [sys.executable, "-c", "pass"]
    assert build_in_parallel([quick, sleep, quick], workers=1, budget_s=3, what="three") == [0, None, None]


def test_compare_impls_rates_every_implementation_and_compares_the_last_with_the_first(monkeypatch):
    """Timings stubbed (CPU): GB/s and TFLOP/s from the graph time, × and max_rel_diff on the
    last row only, and a failing implementation recorded as an error row without rates."""
    from bench import common

    times = {"slow": 2.0, "fast": 0.5}
    current = {}

    def fake_measure(fn, graph):
        fn()
        if current["impl"] == "broken":
            raise RuntimeError("out of memory")
        return {"ms": 9.0, "graph_ms": times[current["impl"]]}

    def run(impl):
        current["impl"] = impl
        return torch.tensor([1.0, -4.0]) if impl == "slow" else torch.tensor([1.0, -3.0])

    monkeypatch.setattr(common, "measure_cuda", fake_measure)
    rows = common.compare_impls(run, ("slow", "fast"), {"layer": "l0"}, floor_bytes=4e6, flops=2e9)
    assert [r["impl"] for r in rows] == ["slow", "fast"] and all(r["layer"] == "l0" for r in rows)
    assert rows[0]["GB/s"] == 2.0 and rows[1]["GB/s"] == 8.0 and rows[1]["TFLOP/s"] == 4.0
    assert "× slow" not in rows[0] and rows[1]["× slow"] == 4.0 and rows[1]["max_rel_diff"] == 0.25
    # Outputs that are tuples (gradients) compare as one flat vector; no floors, no rates.
    rows = common.compare_impls(lambda impl: (run(impl), torch.ones(2)), ("slow", "fast"), {})
    assert rows[1]["max_rel_diff"] == 0.25 and "GB/s" not in rows[1] and "TFLOP/s" not in rows[1]
    times["broken"] = None
    rows = common.compare_impls(run, ("slow", "broken"), {}, floor_bytes=1.0)
    assert "out of memory" in rows[1]["error"] and "GB/s" not in rows[1] and "× slow" not in rows[1]
