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


def test_competitors_run_only_at_their_shapes_stride_1_included():
    specs = ra.build_specs([1, 2], [0, 1], ["ours", "compile", "flex"], ["fwd", "fwdbwd"], ["attention", "logits"],
                           competitors={(1, 0), (2, 1)})
    timed = {(s["op"], s["stride"], s["level"], s["impl"]) for s in specs}
    assert {t for t in timed if t[3] != "ours"} == {
        ("row_attention", 1, 0, "compile"), ("row_attention", 1, 0, "flex"),
        ("row_attention", 2, 1, "compile"), ("row_attention", 2, 1, "flex")}
    assert {(t[1], t[2]) for t in timed if t[0] == "row_logits"} == {(1, 0), (2, 0)}
    assert len(specs) == 2 * len(timed) and not any("caller_thread" in s for s in specs)
    only_logits = ra.build_specs([2], [0, 1], ["ours", "eager"], ["fwd"], ["logits"], set(), caller_thread=True)
    assert [(s["op"], s["impl"], s["caller_thread"]) for s in only_logits] == [("row_logits", "ours", True),
                                                                               ("row_logits", "eager", True)]
