"""bench/row_attention.py's bookkeeping (the timings themselves run only on a GPU)."""
import json

import pytest
import torch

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


@pytest.mark.parametrize("caller_thread", [False, True])
def test_fwdbwd_runs_the_backward_on_the_chosen_thread(monkeypatch, caller_thread):
    seen = []

    class Probe(torch.autograd.Function):
        @staticmethod
        def forward(ctx, x):
            return x * 2

        @staticmethod
        def backward(ctx, grad):
            seen.append(torch._C._is_multithreading_enabled())
            return grad * 2

    monkeypatch.setattr(ra, "try_measure", lambda fn, graph: {"grads": fn()})
    x = torch.randn(3, requires_grad=True)
    (dx,) = ra.measure(Probe.apply, [x], "fwdbwd", caller_thread)["grads"]
    assert seen == [not caller_thread] and torch._C._is_multithreading_enabled()
    assert dx.shape == x.shape
