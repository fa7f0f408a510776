"""bench/window_attention.py's bookkeeping (the timings themselves run only on a GPU)."""
import sys

import pytest
import torch

from bench.window_attention import add_speedups, targets


def row(competitor, ms, graph_ms=None, mode="fwd+bwd", **extra):
    r = dict(dtype="bf16", shape="s2l0", mode=mode, competitor=competitor, ms=ms, **extra)
    if graph_ms is not None:
        r["graph_ms"] = graph_ms
    return r


def test_speedups_use_the_fastest_other_competitor_of_the_same_group_by_each_timing():
    rows = [row("triton", 1.4, 0.25), row("sdpa", 3.5, 3.0), row("eager", 4.2, 4.0),
            row("triton", 0.07, 0.065, mode="fwd"), row("sdpa", 1.4, 1.35, mode="fwd"),
            row("compiled", 0.5, mode="fwd"),  # never captured: no graph speed-up for this group
            {**row("sdpa", 0.1, 0.05), "shape": "s3l0"}]  # another shape's group
    add_speedups(rows)
    assert rows[0]["speedup"] == pytest.approx(3.5 / 1.4)
    assert rows[0]["graph_speedup"] == pytest.approx(3.0 / 0.25)
    assert rows[3]["speedup"] == pytest.approx(0.5 / 0.07)
    assert "graph_speedup" not in rows[3]
    assert all("speedup" not in r for r in rows if r["competitor"] != "triton")


def test_targets_say_when_only_the_graph_replays_meet_them():
    rows = [row("triton", 1.4, 0.25, speedup=2.5, graph_speedup=12.0, peak_mb=112.0),
            row("triton", 0.075, 0.067, mode="fwd", pct_hbm=44.6, graph_pct_hbm=50.0)]
    lines = targets(rows)
    assert any("2.50x" in line and "12.00x in graphs" in line and "graph replay only" in line for line in lines)
    assert any("44.6 %" in line and "50.0 % in graphs" in line and "graph replay only" in line for line in lines)
    rows[1].update(pct_hbm=51.0)
    rows[0].update(graph_speedup=2.9)
    lines = targets(rows)
    assert any(line.startswith("fwd s2l0") and line.endswith(": met") for line in lines)
    assert any(line.startswith("fwd+bwd s2l0") and line.endswith("MISSED") for line in lines)


@pytest.mark.parametrize("options", [["--dynamic"], ["--shift", "0", "--layout", "separate", "--modes", "fwd"]])
def test_the_compiled_competitors_are_built_once_per_group_as_the_timed_run_calls_them(monkeypatch, options):
    import bench.window_attention as wa

    batches = []
    monkeypatch.setattr(wa.common, "build_in_parallel",
                        lambda batch, workers, budget_s, what: batches.append((batch, workers, budget_s)) or [0] * len(batch))
    args = wa.build_parser().parse_args(["--shapes", "s2l0,s3l1", "--dtypes", "bf16,fp16", "--competitors",
                                         "triton,compiled,sdpa", "--compile-workers", "2", "--compile-budget-s", "50",
                                         *options])
    wa.warm_compiled(args)
    (commands, workers, budget_s), = batches
    assert (workers, budget_s) == (2, 50)
    assert sorted(c[c.index("--warm") + 1] for c in commands) == ["s2l0:bf16", "s2l0:fp16", "s3l1:bf16", "s3l1:fp16"]
    for command in commands:
        assert command[:3] == [sys.executable, "-m", "bench.window_attention"]
        child = wa.build_parser().parse_args(command[3:])
        assert child.competitors == ["compiled"]  # only what Inductor builds
        assert (child.modes, child.shift, child.layout, child.dynamic) == (args.modes, args.shift, args.layout, args.dynamic)
    batches.clear()
    wa.warm_compiled(wa.build_parser().parse_args(["--competitors", "triton,sdpa"]))
    wa.warm_compiled(wa.build_parser().parse_args(["--compile-workers", "0"]))
    assert batches == []


@pytest.mark.parametrize("caller_thread", [False, True])
def test_forward_backward_calls_pick_the_autograd_thread_mode(caller_thread):
    import bench.window_attention as wa

    seen = []

    class Probe(torch.autograd.Function):
        @staticmethod
        def forward(ctx, q, k, v, table):
            return q * 1

        @staticmethod
        def backward(ctx, grad):
            seen.append(torch._C._is_multithreading_enabled())
            return grad, grad, grad, torch.zeros(169, 1)

    args = wa.build_parser().parse_args(["--modes", "fwd+bwd", "--competitors", "triton"]
                                        + (["--autograd-caller-thread"] if caller_thread else []))
    q, k, v = (torch.randn(1, 2, 2, 1, 16, requires_grad=True) for _ in range(3))
    table = torch.randn(169, 1, requires_grad=True)
    fns = {"triton": lambda q, k, v, table, **kwargs: Probe.apply(q, k, v, table)}
    (call,) = wa.calls(fns, args, q, k, v, table, torch.ones_like(q)).values()
    call()
    assert seen == [not caller_thread] and torch._C._is_multithreading_enabled()
