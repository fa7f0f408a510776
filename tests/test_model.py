"""The AAUformer model: shapes, finiteness, gradients, topology, predict()."""
import copy

import numpy as np
import pytest
import torch

import aau_kernels as ak
import aauformer as a
from aauformer.config import PAPER_PARAMETERS_M
from aauformer.imaging import normalize, to_batch


@pytest.fixture(scope="module")
def base():
    torch.manual_seed(0)
    return a.build_model("base").eval()


@pytest.mark.parametrize("size", [(37, 53), (75, 100)])
@pytest.mark.parametrize("stride", [1, 2, 3, 4])
def test_output_shapes_and_finite(base, rng, size, stride):
    h, w = size
    left, right = (torch.randn(2, 3, h, w, generator=rng) for _ in range(2))
    with torch.no_grad():
        out = base(left, right, stride=stride)
    lh, lw = -(-h // stride), -(-w // stride)
    assert out["disp"].shape == out["occ"].shape == (2, h, w)
    assert out["disp_low"].shape == out["occ_low"].shape == (2, lh, lw)
    assert out["log_plan"].shape == (2, lh, lw + 1, lw + 1)
    for key in ("disp", "occ", "disp_low", "occ_low"):
        assert torch.isfinite(out[key]).all(), key
    assert (out["disp_low"] >= 0).all()
    assert ((out["occ"] >= 0) & (out["occ"] <= 1)).all()
    rows = out["log_plan"].exp()[..., :lw, :].sum(-1)
    torch.testing.assert_close(rows, torch.ones_like(rows), rtol=1e-4, atol=1e-4)


def test_batch_items_are_independent(base, rng):
    """Sample 0 of a batch of two equals the same sample alone (no batch-global statistics)."""
    left, right = (torch.randn(2, 3, 40, 48, generator=rng) for _ in range(2))
    with torch.no_grad():
        pair = base(left, right, stride=2)
        single = base(left[:1], right[:1], stride=2)
    torch.testing.assert_close(pair["disp"][:1], single["disp"], rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("stride", [2, 3])
def test_inference_path_matches_the_autograd_path(base, rng, stride):
    """Without autograd the log plan overwrites the scores (row_logits into a buffer, sinkhorn_
    in place); with it they are two tensors. Same outputs, with padding rows and columns at
    every level and a batch of two (the valid rows are then a slice that needs a copy)."""
    left, right = (torch.randn(2, 3, 35, 58, generator=rng) for _ in range(2))
    with torch.no_grad():
        in_place = base(left, right, stride=stride)
    with torch.enable_grad():
        autograd = base(left, right, stride=stride)
    assert autograd["log_plan"].requires_grad
    for key in ("disp", "occ", "disp_low", "occ_low", "log_plan"):
        torch.testing.assert_close(in_place[key], autograd[key].detach(), rtol=1e-5, atol=1e-5, msg=key)


def _context_adjustment_by_definition(cal, disparity, occlusion, image):
    """SPEC's context adjustment with plain concatenations and the modules' own convolutions."""
    mean = disparity.mean(dim=(1, 2, 3), keepdim=True)
    std = disparity.std(dim=(1, 2, 3), keepdim=True, correction=0)
    d = (disparity - mean) / (std + 1e-6)
    x = cal.disp_in(torch.cat([d, image], dim=1))
    for block in cal.disp_blocks:
        x = x + block.conv2(torch.relu(block.conv1(torch.cat([d, x], dim=1))))
    refined = (d + cal.disp_out(x)) * std + mean
    return refined, torch.sigmoid(cal.occ(torch.cat([(occlusion - 0.5) / 0.5, image], dim=1)))


@pytest.mark.parametrize("features", [16, 12])
@pytest.mark.parametrize("channel_multiple", [1, 8])
def test_context_adjustment_matches_its_definition(rng, channel_multiple, features):
    """The channel-aligned context adjustment (the padded features as the residual stream, each
    block building its conv1 input, zero-padded kernels) equals the plain definition in
    float64, with the same gradients for the parameters and the inputs (with and without
    recompute), and under bf16 autocast within bf16 rounding; also with a feature count that
    is not a multiple of the alignment (the features then carry zero channels)."""
    from aauformer.head import ContextAdjustmentLayer

    torch.manual_seed(0)
    cal = ContextAdjustmentLayer(blocks=2, features=features)
    for p in cal.parameters():
        p.data.normal_(0, 0.3)
    disparity = torch.rand(2, 1, 21, 30, generator=rng) * 20
    occlusion = torch.rand(2, 1, 21, 30, generator=rng)
    image = torch.randn(2, 3, 21, 30, generator=rng)
    cal64 = copy.deepcopy(cal).double()

    def run(fn):
        inputs = [t.double().requires_grad_() for t in (disparity, occlusion, image)]
        cal64.zero_grad()
        outputs = fn(*inputs)
        (outputs[0].sum() + outputs[1].square().sum()).backward()
        grads = {n: p.grad.clone() for n, p in cal64.named_parameters()}
        grads.update({name: t.grad for name, t in zip(("disparity", "occlusion", "image"), inputs)})
        return [o.detach() for o in outputs], grads

    expected, expected_grads = run(lambda *t: _context_adjustment_by_definition(cal64, *t))
    for recompute in (False, True):  # with recompute the blocks and the occlusion branch run again
        cal64.recompute = recompute
        got, grads = run(lambda *t: cal64(*t, channel_multiple=channel_multiple))
        for g, e in zip(got, expected):
            assert g.is_contiguous()
            torch.testing.assert_close(g, e, rtol=1e-10, atol=1e-10)
        for name, g in expected_grads.items():
            torch.testing.assert_close(grads[name], g, rtol=1e-8, atol=1e-10, msg=name)

    refined, occ = cal(disparity, occlusion, image, channel_multiple=channel_multiple)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        refined_bf16, occ_bf16 = cal(disparity, occlusion, image, channel_multiple=channel_multiple)
    assert refined_bf16.dtype == occ_bf16.dtype == torch.float32
    torch.testing.assert_close(refined_bf16, refined, rtol=0, atol=0.05 * refined.std().item())
    torch.testing.assert_close(occ_bf16, occ, rtol=0, atol=0.03)


def test_context_adjustment_convolutions_are_channel_aligned(rng):
    """With channel_multiple=8 every convolution reads a channels-last input and reads and
    writes a multiple of 8 channels (what cuDNN's tensor-core kernels need)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    from aauformer.head import ContextAdjustmentLayer

    class Convolutions(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.seen = []

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func is torch.ops.aten.convolution.default:
                x, weight = args[0], args[1]
                self.seen.append((x.shape[1], weight.shape[0], x.is_contiguous(memory_format=torch.channels_last)))
            return func(*args, **(kwargs or {}))

    cal = ContextAdjustmentLayer(blocks=3)
    disparity, occlusion, image = torch.rand(1, 1, 9, 14), torch.rand(1, 1, 9, 14), torch.randn(1, 3, 9, 14)
    with torch.no_grad(), Convolutions() as mode:
        cal(disparity, occlusion, image, channel_multiple=8)
    assert len(mode.seen) == 2 + 2 * 3 + 5
    for cin, cout, channels_last in mode.seen:
        assert cin % 8 == 0 and cout % 8 == 0 and channels_last, mode.seen


@pytest.mark.parametrize("channel_multiple, features, n", [(1, 16, 1), (8, 16, 1), (8, 12, 2)])
def test_context_adjustment_fused_inference_matches_the_unfused_layer(rng, channel_multiple, features, n, monkeypatch):
    """On the triton backend without autograd every convolution of the context adjustment is one
    ``conv3x3`` call with its ReLU or residual add fused (each block's conv1 reading the
    disparity as its lead channel), and the outputs are the unfused
    layer's (float32 within rounding, bf16 autocast within bf16 rounding); under autograd the
    layer keeps the unfused path."""
    pytest.importorskip("aau_kernels.conv3x3.triton")
    from aauformer import conv as conv_module
    from aauformer.head import ContextAdjustmentLayer

    torch.manual_seed(0)
    unfused = ContextAdjustmentLayer(blocks=2, features=features, backend="torch")
    for p in unfused.parameters():
        p.data.normal_(0, 0.3)
    fused = ContextAdjustmentLayer(blocks=2, features=features, backend="triton")
    fused.load_state_dict(unfused.state_dict())
    epilogues, conv3x3 = [], ak.conv3x3

    def counted(x, weight, bias, *, relu, residual, lead=None, backend):
        epilogue = "relu" if relu else "residual" if residual is not None else None
        epilogues.append(epilogue if lead is None else f"lead {lead.shape[1]}, {epilogue}")
        assert backend == "triton"
        return conv3x3(x, weight, bias, relu=relu, residual=residual, lead=lead, backend=backend)

    monkeypatch.setattr(conv_module.ak, "conv3x3", counted)
    # features 12 with a multiple of 8: x carries 4 zero channels, which conv1 reads with zero weights
    disparity = torch.rand(n, 1, 11, 17, generator=rng) * 20
    occlusion = torch.rand(n, 1, 11, 17, generator=rng)
    image = torch.randn(n, 3, 11, 17, generator=rng)
    with torch.no_grad():
        expected = unfused(disparity, occlusion, image, channel_multiple=channel_multiple)
        assert epilogues == []
        got = fused(disparity, occlusion, image, channel_multiple=channel_multiple)
        # disp_in, each block's conv1 (ReLU) and conv2 (residual), disp_out, the occlusion branch
        assert epilogues == [None] + ["lead 1, relu", "residual"] * 2 + [None, None, "relu", None, "relu", None]
        for g, e in zip(got, expected):
            torch.testing.assert_close(g, e, rtol=1e-4, atol=1e-4 * e.abs().max().item())
        with torch.autocast("cpu", dtype=torch.bfloat16):
            got_bf16 = fused(disparity, occlusion, image, channel_multiple=channel_multiple)
            expected_bf16 = unfused(disparity, occlusion, image, channel_multiple=channel_multiple)
    # Triton's interpreter rounds float32 to bf16 toward zero (3.6 and 3.9; a GPU rounds to
    # nearest), which doubles the fused layers' rounding error here: 0.05·std was exceeded on
    # about one seed in fifty (at most 1.5× it in 180 seeds), 0.1·std leaves that margin twice.
    for g, e, tolerance in zip(got_bf16, expected_bf16, (0.1 * expected[0].std().item(), 0.03)):
        assert g.dtype == torch.float32
        torch.testing.assert_close(g, e, rtol=0, atol=tolerance)
    epilogues.clear()
    fused(disparity.requires_grad_(), occlusion, image, channel_multiple=channel_multiple)[0].sum().backward()
    assert epilogues == []


@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")
def test_context_adjustment_traces_and_the_trace_fits_other_sizes(rng):
    """torch.jit.trace of the context adjustment (the ones channel's count once reached
    TorchScript as Tensor + bool, which its alias analysis rejects); the trace, run at another
    size, gives the module's own outputs."""
    from aauformer.head import ContextAdjustmentLayer

    cal = ContextAdjustmentLayer(blocks=2).eval()

    def inputs(h, w):
        return torch.rand(1, 1, h, w) * 10, torch.rand(1, 1, h, w), torch.randn(1, 3, h, w)

    with torch.no_grad():
        traced = torch.jit.trace(cal, inputs(12, 20))
        other = inputs(17, 9)
        for got, want in zip(traced(*other), cal(*other)):
            torch.testing.assert_close(got, want, rtol=0, atol=0)


@pytest.mark.parametrize("channel_multiple", [1, 8])
def test_rstb_bottleneck_with_padded_channels_matches_the_plain_convolutions(rng, channel_multiple, monkeypatch):
    """The RSTB bottleneck on C/4 channels padded to a multiple of 8 (C = 36: 9 → 16) equals the
    three plain convolutions in float64, gradients included; padded, each convolution reads
    and writes a multiple of 8 channels."""
    from aauformer.swin import ConvBottleneck

    torch.manual_seed(0)
    block = ConvBottleneck(36).double()
    x = torch.randn(2, 36, 11, 13, generator=rng, dtype=torch.float64).to(memory_format=torch.channels_last)

    def run(fn):
        leaf = x.clone().requires_grad_()
        block.zero_grad()
        out = fn(leaf)
        out.square().sum().backward()
        return out.detach(), leaf.grad, {n: p.grad.clone() for n, p in block.named_parameters()}

    expected = run(lambda t: torch.nn.Sequential(*block)(t))
    got = run(lambda t: block(t, channel_multiple=channel_multiple))
    torch.testing.assert_close(got[0], expected[0], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(got[1], expected[1], rtol=1e-10, atol=1e-12)
    for name, g in expected[2].items():
        torch.testing.assert_close(got[2][name], g, rtol=1e-10, atol=1e-12, msg=name)
    channels = []
    original = torch.nn.functional.conv2d

    def recording(inp, weight, *args, **kwargs):
        channels.append((inp.shape[1], weight.shape[0]))
        return original(inp, weight, *args, **kwargs)

    monkeypatch.setattr(torch.nn.functional, "conv2d", recording)
    with torch.no_grad():
        block(x, channel_multiple=channel_multiple)
    assert channels == ([(36, 9), (9, 9), (9, 36)] if channel_multiple == 1 else [(36, 16), (16, 16), (16, 36)])


def test_a_bias_folds_only_into_an_odd_same_padded_kernel():
    from aauformer.conv import aligned_cat, aligned_conv

    torch.manual_seed(0)
    x = torch.randn(1, 3, 5, 6, dtype=torch.float64)
    conv = torch.nn.Conv2d(3, 4, 3, padding=1).double()
    folded = aligned_conv(aligned_cat([x], 8, ones=True), conv, 8, fold_bias=True)
    torch.testing.assert_close(folded[:, :4], conv(x), rtol=1e-12, atol=1e-12)  # borders included
    assert folded[:, 4:].abs().max() == 0
    with pytest.raises(ValueError, match="odd kernel with 'same' padding, got 2x2 with padding"):
        aligned_conv(aligned_cat([x], 1, ones=True), torch.nn.Conv2d(3, 4, 2).double(), 4, fold_bias=True)


def test_relu_masks_its_incoming_gradient_in_place(rng):
    """The head's ReLU: the gradient of F.relu in float64, written into the buffer it received
    (one activation-sized tensor fewer at the backward's peak), and out of place for an expanded
    gradient (which has no room for in-place writes)."""
    from aauformer.conv import ReLUBeforeConv as ReLU

    seen = {}

    class Probe(torch.autograd.Function):  # a copy whose backward notes the gradient it receives
        @staticmethod
        def forward(ctx, t):
            return t.clone()

        @staticmethod
        def backward(ctx, grad):
            seen["out"] = grad.data_ptr()
            return grad

    x = torch.randn(2, 5, 7, 3, generator=rng, dtype=torch.float64).to(memory_format=torch.channels_last)
    x.requires_grad_()
    weight = torch.randn(2, 5, 7, 3, generator=rng, dtype=torch.float64)
    y = ReLU()(Probe.apply(x))
    y.register_hook(lambda grad: seen.update(into=grad.data_ptr()))
    (y * weight).sum().backward()
    torch.testing.assert_close(x.grad, weight * (x > 0), rtol=0, atol=0)
    assert seen["into"] == seen["out"]

    x.grad = None
    ReLU()(Probe.apply(x)).sum().backward()  # the sum's gradient is an expanded scalar
    torch.testing.assert_close(x.grad, (x > 0).double(), rtol=0, atol=0)
    assert torch.equal(ReLU()(x.detach().clone()), x.detach().relu())  # without autograd: relu_


def _saved_bytes(fn) -> int:
    """Bytes of the distinct storages autograd keeps for the backward of ``fn()``."""
    storages = {}

    def pack(t):
        storages[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = fn()
    return out, sum(storages.values())


def test_recompute_keeps_gradients_and_frees_activations(rng):
    """``recompute`` (the head's residual blocks and occlusion branch, the Swin blocks' attention
    branches, the MLPs' hidden activations) gives the same gradients while autograd keeps far fewer
    bytes."""
    left, right = (torch.randn(1, 3, 48, 80, generator=rng) for _ in range(2))
    disp = torch.rand(1, 48, 80, generator=rng) * 8 + 1
    grads, saved = {}, {}
    for recompute in (False, True):
        torch.manual_seed(3)
        model = a.build_model("base", recompute=recompute)
        out, saved[recompute] = _saved_bytes(lambda: model(left, right, stride=2))
        a.AAUformerLoss()(out, disp)["total"].backward()
        grads[recompute] = {n: p.grad for n, p in model.named_parameters()}
    assert saved[True] < 0.45 * saved[False], saved  # 0.39 (0.51 with the first Linear kept, 0.79 without the attention branches)
    for name, g in grads[False].items():
        torch.testing.assert_close(grads[True][name], g, rtol=1e-5, atol=1e-7, msg=name)


@pytest.mark.skipif(not {"cpp", "triton"} <= set(ak.available_backends()), reason="needs the cpp and triton backends")
def test_matching_scores_are_freed_before_the_head(rng, monkeypatch):
    """The Triton transport keeps only its plan for the backward, so the [N·h, w, w] scores (as
    large as the plan) must be gone before the head's full-resolution work, where a training
    step's memory peaks. (The reference's and the C++ transports save the scores themselves.)"""
    import weakref

    from aauformer.cross import CrossAttention

    model = a.build_model("base", backend="cpp", embed_dim=16, num_heads=(1, 2, 4, 8), cal_blocks=2).train()
    model.head.backend = "triton"  # only the transport runs on Triton (the interpreter is slow)
    scores, alive_in_head = [], []
    matching_scores = CrossAttention.matching_scores

    def spy(self, *args, **kwargs):
        out = matching_scores(self, *args, **kwargs)
        scores.append(weakref.ref(out))
        return out

    monkeypatch.setattr(CrossAttention, "matching_scores", spy)
    model.head.register_forward_pre_hook(lambda module, args: alive_in_head.append(scores[-1]() is not None))
    left, right = (torch.randn(1, 3, 16, 24, generator=rng) for _ in range(2))
    out = model(left, right, stride=4)
    assert out["log_plan"].requires_grad and alive_in_head == [False]


@pytest.mark.parametrize("channel_multiple", [1, 8])
def test_recomputed_residual_blocks_keep_only_the_features(rng, channel_multiple, monkeypatch):
    """Under recompute each residual block of the context adjustment keeps its input features
    (padded to the channel multiple) and the shared normalised disparity, not the wider conv1
    input [disparity, features, ones, zeros]."""
    from aauformer import head as head_module
    from aauformer.conv import round_up

    cal = head_module.ContextAdjustmentLayer(blocks=3, features=12, recompute=True)
    kept = {}
    recomputed = head_module.recomputed

    def spy(fn, *args, recompute):
        kept.update({t.untyped_storage().data_ptr(): t.untyped_storage().nbytes() for t in args
                     if isinstance(t, torch.Tensor)})
        return recomputed(fn, *args, recompute=recompute)

    monkeypatch.setattr(head_module, "recomputed", spy)
    h, w = 9, 14
    disparity = torch.rand(1, 1, h, w, generator=rng, requires_grad=True)
    refined, occ = cal(disparity, torch.rand(1, 1, h, w, generator=rng), torch.randn(1, 3, h, w, generator=rng),
                       channel_multiple=channel_multiple)
    features = round_up(12, channel_multiple)
    occlusion_input = round_up(1 + 3 + 1, channel_multiple)
    per_pixel = 3 * features + 1 + occlusion_input  # 3 blocks' features, the disparity, the occlusion branch
    assert sum(kept.values()) == per_pixel * h * w * 4
    (refined.sum() + occ.sum()).backward()
    assert disparity.grad is not None and torch.isfinite(disparity.grad).all()


def test_parameter_counts_and_sizes():
    states = {n: a.build_model(n).state_dict() for n in ("base", "middle", "large")}
    for name, state in states.items():
        count = sum(v.numel() for v in state.values())
        assert abs(count / 1e6 - PAPER_PARAMETERS_M[name]) <= 0.05 * PAPER_PARAMETERS_M[name], (name, count)
    # the sizes differ in the Swin blocks only: everything outside them is the same
    outside = {n: sum(v.numel() for k, v in state.items() if ".blocks." not in k) for n, state in states.items()}
    assert len(set(outside.values())) == 1, outside


def test_eight_cross_blocks_and_skips():
    model = a.build_model("base")
    crosses = [m for m in model.modules() if isinstance(m, a.model.CrossAttention)]
    assert len(crosses) == 8
    assert set(model.skip_fuse) == {"2", "1", "0"}
    assert set(a.build_model("base", skips=1).skip_fuse) == {"2"}


@pytest.mark.parametrize("overrides", [dict(ape=False), dict(rpe=False), dict(skips=0), dict(skip_position="after_cross")])
def test_ablation_switches_run(rng, overrides):
    model = a.build_model("base", **overrides).eval()
    left, right = (torch.randn(1, 3, 32, 40, generator=rng) for _ in range(2))
    with torch.no_grad():
        out = model(left, right, stride=2)
    assert torch.isfinite(out["disp"]).all()


def test_rpe_changes_scores(rng):
    torch.manual_seed(3)
    with_rpe = a.build_model("base").eval()
    without = a.build_model("base", rpe=False).eval()
    without.load_state_dict(with_rpe.state_dict())
    left, right = (torch.randn(1, 3, 32, 40, generator=rng) for _ in range(2))
    with torch.no_grad():
        assert not torch.allclose(with_rpe(left, right, 2)["log_plan"], without(left, right, 2)["log_plan"])


def test_bad_inputs(base):
    x = torch.zeros(1, 3, 32, 32)
    with pytest.raises(ValueError, match="same shape"):
        base(x, torch.zeros(1, 3, 32, 40))
    with pytest.raises(ValueError, match="at least 16"):
        base(torch.zeros(1, 3, 8, 32), torch.zeros(1, 3, 8, 32))
    for stride in (5, 2.0, True):
        with pytest.raises(ValueError, match="stride must be one of"):
            base(x, x, stride=stride)
    with pytest.raises(ValueError, match=r"\[N, 3, H, W\]"):
        base(torch.zeros(1, 1, 32, 32), torch.zeros(1, 1, 32, 32))
    with pytest.raises(TypeError, match="left is torch.float64 but the model's weights are torch.float32"):
        base(x.double(), x.double())
    with pytest.raises(TypeError, match="right is torch.float16"):
        base(x, x.half())
    with pytest.raises(ValueError, match="right is on meta but the model is on cpu"):
        base(x, x.to("meta"))
    with pytest.raises(ValueError, match="model name"):
        a.build_model("huge")
    with pytest.raises(ValueError, match="recompute must be True or False, got 'false'"):
        a.build_model("base", recompute="false")  # what `--set recompute=false` would pass


def test_predict_accepts_numpy_gray_and_tensors(base, rng):
    left = (torch.rand(30, 41, 3, generator=rng) * 255).numpy().astype(np.uint8)
    right = np.roll(left, -2, axis=1)
    pred = base.predict(left, right, stride=4)
    assert pred.disparity.shape == pred.occlusion.shape == (30, 41)
    gray = base.predict(left[..., 0], right[..., 0], stride=4)
    assert gray.disparity.shape == (30, 41)
    t = base.predict(torch.from_numpy(left).permute(2, 0, 1), torch.from_numpy(right).permute(2, 0, 1), stride=4)
    np.testing.assert_allclose(t.disparity, pred.disparity, rtol=1e-5, atol=1e-4)
    with torch.no_grad():
        out = base(normalize(torch.from_numpy(left).permute(2, 0, 1)[None].float()),
                   normalize(torch.from_numpy(right).permute(2, 0, 1)[None].float()), 4)
    np.testing.assert_allclose(pred.disparity, out["disp"][0].clamp_min(0).numpy(), rtol=1e-5, atol=1e-4)


def test_a_band_takes_the_position_embedding_of_its_rows_in_the_whole_image(base, rng):
    """``image_rows`` gives a band the APE rows it has in the full image: the same slice of the
    full image's embedding, the padding below replicating the band's last row."""
    full_h, valid_w, top, band_h = 37, 29, 11, 9
    full = base._ape(full_h, valid_w, full_h, valid_w)
    band = base._ape(band_h, valid_w, 16, 32, top, full_h)
    assert band.shape == (1, 16, 32, base.cfg.embed_dim)
    assert torch.equal(band[:, :band_h, :valid_w], full[:, top:top + band_h])
    assert torch.equal(band[:, band_h:, :valid_w], full[:, top + band_h - 1:top + band_h].expand(-1, 16 - band_h, -1, -1))

    left, right = (torch.randn(1, 3, 27, 40, generator=rng) for _ in range(2))
    with torch.no_grad():
        whole = base(left, right, stride=3)["disp"]
        assert torch.equal(base(left, right, stride=3, image_rows=(0, 27))["disp"], whole)
        assert not torch.allclose(base(left, right, stride=3, image_rows=(12, 90))["disp"], whole)
    for bad in ((4, 90), (-3, 90), (6, 30)):  # not a multiple of 3; above the image; below its bottom
        with pytest.raises(ValueError, match="image_rows=.*multiple of the stride 3"):
            base(left, right, stride=3, image_rows=bad)


def test_predict_rejects_pixels_outside_0_255():
    image = np.full((20, 24, 3), 200, np.uint8)
    for ok in (image, image.astype(np.int64), image / 1.0, image.tolist(), torch.from_numpy(image).permute(2, 0, 1)):
        assert to_batch(ok)[0].max() == 200
    with pytest.raises(ValueError, match="left has values up to 51400, not 0..255: convert 16-bit"):
        to_batch(image.astype(np.uint16) * 257, "left")
    with pytest.raises(ValueError, match="values up to 51400"):
        to_batch(torch.from_numpy(image.astype(np.int32) * 257).permute(2, 0, 1))
    for bad in (image > 0, image.astype(np.complex64), torch.from_numpy(image > 0).permute(2, 0, 1)):
        with pytest.raises(TypeError, match="pixels; expected uint8 or float values in"):
            to_batch(bad, "right")
    for unit in (image / 255.0, torch.from_numpy(image / 255.0).permute(2, 0, 1).float()):
        with pytest.warns(UserWarning, match=r"values up to 0.784.*multiply \[0, 1\] images by 255"):
            to_batch(unit, "left")
    for big in (image * 257.0, torch.from_numpy(image * 257.0).permute(2, 0, 1)):
        with pytest.raises(ValueError, match="left has values up to 51400, not 0..255"):
            to_batch(big, "left")
    for normalised in (image / 100.0 - 3, torch.from_numpy(image / 100.0 - 3).permute(2, 0, 1)):
        with pytest.raises(ValueError, match="left has values down to -1, not 0..255: pass images here"):
            to_batch(normalised, "left")
    holed = image / 1.0
    holed[3, 4, 1] = np.nan
    for bad in (holed, torch.from_numpy(holed).permute(2, 0, 1), np.where(holed > 0, np.inf, 0)):
        with pytest.raises(ValueError, match="right has NaN or infinite pixels"):
            to_batch(bad, "right")


def test_the_0_1_warning_names_the_callers_line(tmp_path):
    """``predict``'s no_grad decorator adds frames: the warning still points at the user's call."""
    model = a.build_model("base", embed_dim=16, num_heads=(1, 2, 4, 8), cal_blocks=1)
    image = np.full((16, 16, 3), 0.5)
    with pytest.warns(UserWarning, match=r"multiply \[0, 1\] images by 255") as caught:
        model.predict(image, image, stride=4)
    assert {w.filename for w in caught} == {__file__}


def test_pil_images_are_read_as_rgb_whatever_their_mode(rng):
    """Palette, CMYK and YCbCr images are converted to RGB (their arrays are palette indices or
    other colour spaces); gray and RGB(A) images are read as they are."""
    from PIL import Image

    rgb = Image.fromarray(torch.randint(0, 256, (16, 20, 3), generator=rng, dtype=torch.uint8).numpy())
    for mode in ("P", "CMYK", "YCbCr", "LA", "1"):
        converted = rgb.convert(mode)
        expected = np.asarray(converted.convert("RGB"), np.float32)
        np.testing.assert_array_equal(to_batch(converted)[0][0].permute(1, 2, 0).numpy(), expected)
    gray = rgb.convert("L")
    np.testing.assert_array_equal(to_batch(gray)[0][0, 0].numpy(), np.asarray(gray, np.float32))


def test_predict_restores_every_modules_own_mode(rng):
    model = a.build_model("base", embed_dim=16, num_heads=(1, 2, 4, 8), cal_blocks=1)
    model.train()
    model.head.eval()
    image = np.full((16, 16, 3), 100, np.uint8)
    model.predict(image, image, stride=4)
    assert model.training and not model.head.training and not model.head.cal.training
    assert all(m.training for m in model.encoder.modules())


def test_predict_never_returns_negative_disparity(rng):
    torch.manual_seed(0)
    model = a.build_model("base", embed_dim=16, num_heads=(1, 2, 4, 8), cal_blocks=1).eval()
    with torch.no_grad():
        model.head.cal.disp_out.bias.fill_(-50.0)  # a refinement that overshoots below zero
    left = (torch.rand(3, 24, 40, generator=rng) * 255)
    right = torch.roll(left, -3, dims=-1)
    with torch.no_grad():
        raw = model(normalize(left[None]), normalize(right[None]), 4)["disp"]
    assert (raw < 0).any()
    pred = model.predict(left, right, stride=4)
    assert pred.disparity.min() >= 0
    np.testing.assert_allclose(pred.disparity, raw[0].clamp_min(0).numpy(), rtol=1e-5, atol=1e-4)


def test_unknown_config_field_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown model config field.*embed_dims"):
        a.build_model("base", embed_dims=16)


@pytest.mark.parametrize("field,value,message", [
    ("embed_dim", "abc", "embed_dim must be an integer, got 'abc'"),
    ("embed_dim", 16.0, "embed_dim must be an integer, got 16.0"),
    ("embed_dim", True, "embed_dim must be an integer, got True"),
    ("num_heads", 3, "num_heads must be a sequence of integers, got 3"),
    ("num_heads", (1, 2, 4.5, 8), r"num_heads must be a sequence of integers, got \(1, 2, 4.5, 8\)"),
    ("mlp_ratio", "x", "mlp_ratio must be a number, got 'x'"),
    ("mlp_ratio", 0, "mlp_ratio and temperature must be > 0"),
    ("rpe", 1, "rpe must be True or False, got 1"),
    ("rstb_conv", 3, "rstb_conv must be a string, got 3"),
    ("backend", 1, "backend must be a string or None, got 1"),
    ("ape_grid", (32,), r"ape_grid must be two sizes >= 1 \(rows, columns\), got \(32,\)"),
    ("ape_grid", (0, 4), r"ape_grid must be two sizes >= 1 \(rows, columns\), got \(0, 4\)"),
    ("temperature", 0.0, "mlp_ratio and temperature must be > 0, got 2.0 and 0.0"),
    ("sinkhorn_iters", -1, "sinkhorn_iters and cal_blocks must be >= 0"),
    ("cal_blocks", -1, "sinkhorn_iters and cal_blocks must be >= 0"),
    ("cal_features", 0, "cal_features and cal_expansion >= 1"),
    ("cal_expansion", 0, "cal_features and cal_expansion >= 1"),
])
def test_config_values_of_the_wrong_type_or_range_are_clear_errors(field, value, message):
    with pytest.raises(ValueError, match=message):
        a.AAUformerConfig(**{field: value})


def test_config_takes_lists_and_integer_ratios_in_their_canonical_types():
    cfg = a.AAUformerConfig(num_heads=[1, 2, 4, 8], ape_grid=np.array([4, 8]), mlp_ratio=3, embed_dim=np.int64(16))
    assert (cfg.num_heads, cfg.ape_grid, cfg.mlp_ratio, cfg.embed_dim) == ((1, 2, 4, 8), (4, 8), 3.0, 16)
    assert a.AAUformerConfig(num_heads=range(1, 5), embed_dim=12).num_heads == (1, 2, 3, 4)
    assert type(cfg.mlp_ratio) is float and type(cfg.embed_dim) is int


def test_raw_regression_matches_a_per_pixel_loop(rng):
    """Three taps around the argmax (cut at the edges), renormalised; log-plan in, float64 loop out."""
    from aauformer.head import raw_regression

    r, n, m, stride = 3, 7, 6, 2
    log_plan = torch.randn(r, n + 1, m + 1, generator=rng, dtype=torch.float64)
    log_plan[0, 1, :m] = -50.0
    log_plan[0, 1, 0] = 5.0  # argmax at the first column
    log_plan[1, 2, m - 1] = 9.0  # and at the last one
    disparity, occlusion = raw_regression(log_plan.requires_grad_(True), stride)
    plan = log_plan.detach().exp()
    for k in range(r):
        for i in range(n):
            best = int(plan[k, i, :m].argmax())
            taps = [(j, plan[k, i, j].item()) for j in (best - 1, best, best + 1) if 0 <= j < m]
            mass = sum(t for _, t in taps)
            expected = stride * sum(t / max(mass, 1e-6) * max(i - j, 0) for j, t in taps)
            assert disparity[k, i].item() == pytest.approx(expected, rel=1e-12, abs=1e-12)
            assert occlusion[k, i].item() == pytest.approx(min(max(1 - mass, 0.0), 1.0), abs=1e-12)
    disparity.sum().backward()
    assert torch.isfinite(log_plan.grad).all() and log_plan.grad[:, -1].abs().sum() == 0  # dustbin row unused


@pytest.mark.parametrize("kernel", [2, 3])
@pytest.mark.parametrize("stride", [1, 2, 3, 4])
def test_patch_embedding_is_the_strided_convolution_then_the_norm(rng, kernel, stride):
    """The patches-as-rows product against the strided convolution of the (resized) kernel, in
    float64, on an odd-sized image of whole patches; gradients too."""
    import torch.nn.functional as F
    from aauformer.swin import PatchEmbed

    embed = PatchEmbed(3, 8, kernel, backend="torch").double()
    with torch.no_grad():
        embed.norm.weight.normal_(generator=rng)
        embed.norm.bias.normal_(generator=rng)
        embed.bias.normal_(generator=rng)
    image = torch.randn(2, 3, 5 * stride, 7 * stride, generator=rng, dtype=torch.float64, requires_grad=True)
    norm_inputs = []
    embed.norm.register_forward_pre_hook(lambda module, args: norm_inputs.append(args[0]))
    out = embed(image, stride)
    assert norm_inputs[0].is_contiguous()  # channels-last as the product leaves it: no copy in the norm
    weight = embed.weight if stride == kernel else embed.weight @ getattr(embed, f"resize_{stride}").double()
    conv = F.conv2d(image, weight.reshape(8, 3, stride, stride), embed.bias, stride=stride).permute(0, 2, 3, 1)
    expected = F.layer_norm(conv, (8,), embed.norm.weight, embed.norm.bias, embed.norm.eps)
    assert out.shape == (2, 5, 7, 8)
    torch.testing.assert_close(out, expected, rtol=1e-10, atol=1e-10)
    grad = torch.randn(out.shape, generator=rng, dtype=torch.float64)
    ours = torch.autograd.grad(out, (image, embed.weight), grad)
    theirs = torch.autograd.grad(expected, (image, embed.weight), grad)
    for a_, b_ in zip(ours, theirs):
        torch.testing.assert_close(a_, b_, rtol=1e-10, atol=1e-10)
    if stride > 1:
        with pytest.raises(ValueError, match="multiple of the stride"):
            embed(image[..., :-1], stride)
