"""bench/tune.py's coordinate search (the GPU timing itself runs only on a GPU)."""
import math

import pytest
import torch

from aau_kernels.conv3x3 import triton as conv_triton
from aau_kernels.linear import triton as linear_triton
from aau_kernels.mlp import triton as mlp_triton
from aau_kernels.sinkhorn import triton as sinkhorn_triton
from bench import conv3x3 as conv_bench
from bench import linear as linear_bench
from bench import mlp as mlp_bench
from bench import sinkhorn as sinkhorn_bench
from bench.tune import (CASES, coordinate_search, linear_case, mlp_case, objective, objective_first,
                        rel_diff, sinkhorn_case)

CHOICES = {"a": [0, 1, 2, 3, 4], "b": [0, 1, 2, 3, 4]}


def counting(cost):
    calls = []

    def wrapped(config):
        calls.append(dict(config))
        return cost(config)

    return wrapped, calls


def test_finds_the_optimum_of_a_separable_cost_and_evaluates_each_config_once():
    cost, calls = counting(lambda c: (c["a"] - 3) ** 2 + (c["b"] - 1) ** 2)
    best = coordinate_search({"a": 0, "b": 4}, CHOICES, cost, rounds=2, out_of_time=lambda: False)
    assert best == {"a": 3, "b": 1}
    keys = [tuple(sorted(c.items())) for c in calls]
    assert len(keys) == len(set(keys))
    assert calls[0] == {"a": 0, "b": 4}  # the shipped configuration first


def test_a_second_round_follows_an_interaction_between_parameters():
    # a = 1 opens b = 3, which in turn makes a = 4 the best: only a second pass over a sees it.
    table = {(0, 0): 9, (1, 0): 5, (1, 3): 3, (4, 3): 1}

    def cost(c):
        return table.get((c["a"], c["b"]), 10)

    one = coordinate_search({"a": 0, "b": 0}, CHOICES, cost, rounds=1, out_of_time=lambda: False)
    two = coordinate_search({"a": 0, "b": 0}, CHOICES, cost, rounds=2, out_of_time=lambda: False)
    assert one == {"a": 1, "b": 3}
    assert two == {"a": 4, "b": 3}


def test_failed_configurations_never_win_and_ties_keep_the_shipped_one():
    def cost(c):
        return math.inf if c["a"] == 2 else (1.0 if c["b"] == 3 else 2.0)

    best = coordinate_search({"a": 0, "b": 0}, CHOICES, cost, rounds=1, out_of_time=lambda: False)
    assert best == {"a": 0, "b": 3}


def test_stops_starting_configurations_when_out_of_time():
    cost, calls = counting(lambda c: -c["a"] - c["b"])
    best = coordinate_search({"a": 0, "b": 0}, CHOICES, cost, rounds=1, out_of_time=lambda: len(calls) >= 3)
    assert len(calls) == 3
    assert best == {"a": 2, "b": 0}


def test_zero_rounds_evaluates_only_the_shipped_configuration():
    cost, calls = counting(lambda c: c["a"])
    assert coordinate_search({"a": 1, "b": 1}, CHOICES, cost, rounds=0, out_of_time=lambda: False) == {"a": 1, "b": 1}
    assert calls == [{"a": 1, "b": 1}]


def test_the_objective_is_the_graph_time_of_a_config_with_matching_outputs():
    assert objective({"fwd ms": 0.25, "fwd graph_ms": 0.07, "rel_diff": 0.0}, "fwd") == 0.07
    assert objective({"fwd ms": 0.05, "fwd graph_ms": 0.07, "rel_diff": 0.0}, "fwd") == 0.07  # not the do_bench time
    assert objective({"fwd graph_ms": 0.07, "rel_diff": 0.049}, "fwd") == 0.07
    for unusable in ({"fwd ms": 0.25, "rel_diff": 0.0},  # host-bound median only: no capture
                     {"fwd graph_ms": 0.07, "rel_diff": 0.05},  # outputs differ from the shipped ones
                     {"fwd graph_ms": 0.07},  # an error row: outputs never compared
                     {"fwd+bwd graph_ms": 0.07, "rel_diff": 0.0}):  # another pass's time
        assert objective(unusable, "fwd") == math.inf


def test_objective_pass_goes_first_and_an_unknown_one_is_refused():
    passes = {"fwd+bwd": 1, "fwd": 2}
    assert list(objective_first(passes, "fwd").items()) == [("fwd", 2), ("fwd+bwd", 1)]
    assert objective_first(passes, None) is passes
    with pytest.raises(ValueError, match="no pass 'bwd'"):
        objective_first(passes, "bwd")


def test_rel_diff_compares_finite_entries_and_requires_the_masked_ones_to_agree():
    # A masked Sinkhorn's log-plan is −inf under the mask: the shipped output must compare
    # equal to itself (it was NaN, so no configuration could be timed).
    torch.manual_seed(0)
    want = torch.randn(3, 7, 5)
    want[:, 2:, :3] = -math.inf
    assert rel_diff([want.clone()], [want]) == 0.0
    nudged = want.clone()
    nudged[0, 0, 0] += 0.1 * want[torch.isfinite(want)].abs().max()
    assert rel_diff([nudged], [want]) == pytest.approx(0.1, rel=1e-5)
    unmasked = want.clone()
    unmasked[1, 4, 1] = 0.0
    assert rel_diff([unmasked], [want]) == math.inf
    broken = want.clone()
    broken[0, 0, 4] = math.nan
    assert rel_diff([broken], [want]) == math.inf
    assert rel_diff([want, nudged], [want, want]) == pytest.approx(0.1, rel=1e-5)


def test_the_sinkhorn_search_sweeps_every_shipped_setting(monkeypatch):
    monkeypatch.setattr(sinkhorn_bench, "inputs", lambda *args: (None, None, None))  # no GPU tensors
    _, shipped, choices, setting = sinkhorn_case()
    assert set(shipped) == set(choices) and all(shipped[name] in choices[name] for name in choices)
    assert choices["forward_programs_per_sm"] == [1, 2, 4, 8, 16]
    with setting(dict(shipped, forward_programs_per_sm=2)):
        assert sinkhorn_triton.FORWARD_PROGRAMS_PER_SM == 2
    assert sinkhorn_triton.FORWARD_PROGRAMS_PER_SM == shipped["forward_programs_per_sm"]


def test_the_linear_search_reaches_the_kernels_tile_choice(monkeypatch):
    monkeypatch.setattr(linear_bench, "case", lambda *args, **kwargs: None)  # no GPU tensors
    _, shipped, choices, setting = linear_case()
    assert set(shipped) == set(choices) and all(shipped[name] in choices[name] for name in choices)
    shipped_blocks = linear_triton._blocks(48, 144, torch.bfloat16)
    with setting(dict(shipped, tile_elems=32768, block_rows=256, block_columns=128)):
        assert linear_triton._blocks(48, 144, torch.bfloat16) == (256, 64, 128)
    assert linear_triton._blocks(48, 144, torch.bfloat16) == shipped_blocks


def test_the_mlp_search_replaces_only_level_0s_half_precision_launch(monkeypatch):
    def cpu_case(spec, seed=0):
        c, h = spec["c"], spec["hidden"]
        return torch.zeros(4, c), torch.zeros(h, c), torch.zeros(h), torch.zeros(c, h), torch.zeros(c), torch.zeros(4, c)

    monkeypatch.setattr(mlp_bench, "case", cpu_case)
    launch = mlp_triton.LAUNCH
    _, shipped, choices, setting = mlp_case()
    assert set(shipped) == set(choices) and all(shipped[name] in choices[name] for name in choices)
    assert tuple(shipped.values()) == launch["half"][0][1:]
    with setting(dict(shipped, block_m=256, num_warps=2)):
        half = mlp_triton.LAUNCH["half"]
        assert half[0] == (launch["half"][0][0], 256, shipped["block_h"], 2, shipped["num_stages"])
        assert half[1:] == launch["half"][1:] and mlp_triton.LAUNCH["float32"] == launch["float32"]
    assert mlp_triton.LAUNCH is launch


def test_the_conv3x3_searches_set_the_stages_of_whole_and_masked_channel_rows(monkeypatch):
    def cpu_case(lead_c, c, o, epilogue, seed=0):
        return torch.zeros(1, c, 3, 4), torch.zeros(o, lead_c + c, 3, 3), torch.zeros(o), None, None

    monkeypatch.setattr(conv_bench, "case", cpu_case)
    shipped_stages = (conv_triton.stages(16), conv_triton.stages(8))
    for kernel in ("conv3x3", "conv3x3_conv1", "conv3x3_conv2"):
        _, shipped, choices, setting = CASES[kernel]()
        assert set(shipped) == set(choices) and all(shipped[name] in choices[name] for name in choices)
        assert shipped["stages"] == conv_triton.stages(16)  # the block's layers have whole channel rows
        with setting(dict(shipped, block_pixels=32, stages=4)):
            assert conv_triton.BLOCK_PIXELS == 32 and (conv_triton.stages(16), conv_triton.stages(8)) == (4, 4)
        assert (conv_triton.stages(16), conv_triton.stages(8)) == shipped_stages
