"""bench/mlp.py's shapes (the timings themselves run only on a GPU)."""
import bench.mlp as bm
from bench.window_attention import SHAPES


def test_the_shapes_are_the_swin_blocks_of_every_level_and_preset():
    specs = bm.specs()
    assert [(s["preset"], s["level"]) for s in specs] == [(p, level) for p in ("base", "middle", "large")
                                                         for level in range(4)]
    for s in specs:  # the window attention's token grids at stride 2 (docs/design.md), both views
        b, h, w, heads = SHAPES[f"s2l{s['level']}"]
        assert (s["tokens"], s["c"]) == (b * h * w, 16 * heads)
    assert [s["hidden"] for s in specs if s["level"] == 0] == [96, 144, 156]  # mlp ratios 2, 3, 3.25 of 48
