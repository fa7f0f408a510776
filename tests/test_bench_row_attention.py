"""bench/row_attention.py's bookkeeping (the timings themselves run only on a GPU)."""
import json

import bench.row_attention as ra


def spec(impl, stride=2, level=0, passes="fwd", op="row_attention"):
    return {"op": op, "stride": stride, "level": level, "impl": impl, "pass": passes}


def test_each_compiled_competitor_is_built_once_with_its_backward_where_timed(monkeypatch):
    batches = []
    monkeypatch.setattr(ra, "build_in_parallel", lambda commands, workers, budget_s, what:
                        batches.append((commands, workers)) or [0] * len(commands))
    specs = [spec("ours"), spec("ours", passes="fwdbwd"), spec("compile"), spec("compile", passes="fwdbwd"),
             spec("flex", level=1), spec("flex", stride=1), spec("eager", passes="fwdbwd")]
    ra.warm_compiled(specs, workers=3, budget_s=100)
    (commands, workers), = batches
    assert workers == 3
    built = [json.loads(c[c.index("--warm") + 1]) for c in commands]
    assert sorted((s["impl"], s["stride"], s["level"], s["pass"]) for s in built) == [
        ("compile", 2, 0, "fwdbwd"), ("flex", 1, 0, "fwd"), ("flex", 2, 1, "fwd")]
    batches.clear()
    ra.warm_compiled([spec("ours"), spec("sdpa")], workers=3, budget_s=100)
    ra.warm_compiled(specs, workers=0, budget_s=100)
    assert batches == []
