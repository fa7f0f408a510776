"""Loss terms and occlusion derivation."""
import math
import re
import warnings

import pytest
import torch

import aauformer as a
from aauformer.data import SyntheticConfig, synthetic_pair
from aauformer.imaging import normalize


def step_scene():
    """Background at disparity 2, a foreground bar at disparity 6 on x in [10, 20)."""
    disp = torch.full((1, 3, 32), 2.0)
    disp[..., 10:20] = 6.0
    return disp


def test_occlusion_z_buffer_and_left_border():
    occ = a.occlusion_from_disparity(step_scene())
    expected = torch.zeros(32, dtype=torch.bool)
    expected[:2] = True  # x − 2 < 0
    expected[6:10] = True  # background behind the bar in the right view
    assert torch.equal(occ[0, 0], expected)


def test_occlusion_left_right_consistency():
    left = step_scene()
    right = torch.full_like(left, 2.0)
    right[..., 4:14] = 6.0  # the bar seen from the right camera
    occ = a.occlusion_from_disparity(left, right)
    assert torch.equal(occ, a.occlusion_from_disparity(left))
    left[0, 0, 5] = float("inf")
    assert not a.occlusion_from_disparity(left, right)[0, 0, 5]  # no ground truth: not marked


def test_occlusion_matches_exact_synthetic_mask():
    p = synthetic_pair(SyntheticConfig(64, 96, layers=3), seed=5)
    derived = a.occlusion_from_disparity(torch.from_numpy(p["disp_left"]), torch.from_numpy(p["disp_right"]))
    assert (derived.numpy() == p["occ_left"]).mean() > 0.98


def fake_outputs(n=1, h=2, w=6, stride=2, occluded=1):
    """Outputs whose plan puts all mass of pixel x on column x − 1 (disparity 1 low-res),
    and that of the first ``occluded`` pixels on the dustbin."""
    plan = torch.full((n, h, w + 1, w + 1), 1e-12)
    for x in range(w):
        plan[..., x, w if x < occluded else x - 1] = 1.0
    return {
        "log_plan": plan.log().requires_grad_(True),
        "disp_low": torch.full((n, h, w), 2.0, requires_grad=True),
        "disp": torch.full((n, h * stride, w * stride), 2.0, requires_grad=True),
        "occ": torch.full((n, h * stride, w * stride), 0.5, requires_grad=True),
        "stride": stride,
    }


def test_relative_response_is_zero_at_a_perfect_plan():
    out = fake_outputs()
    disp = torch.full(out["disp"].shape, 2.0)
    occ = torch.zeros(disp.shape, dtype=torch.bool)
    occ[..., :2] = True  # full-res columns of low-res pixel 0
    loss = a.AAUformerLoss()(out, disp, occ)
    assert loss["rr"].item() == pytest.approx(0.0, abs=1e-6)
    assert loss["l1_raw"].item() == 0 and loss["l1"].item() == 0
    assert loss["occ_bce"].item() == pytest.approx(math.log(2), rel=1e-5)


def test_relative_response_interpolates_between_columns():
    out = fake_outputs(occluded=2)
    disp = torch.full(out["disp"].shape, 3.0)  # 1.5 low-res pixels: halfway between two columns
    occ = torch.zeros(disp.shape, dtype=torch.bool)
    occ[..., :4] = True
    loss = a.AAUformerLoss()(out, disp, occ)
    assert loss["rr"].item() == pytest.approx(math.log(2), rel=1e-4)


def test_weights_and_gradients():
    out = fake_outputs()
    disp = torch.full(out["disp"].shape, 5.0)
    only_l1 = a.AAUformerLoss(a.LossWeights(rr=0, l1_raw=0, l1=1, occ_bce=0))(out, disp)
    assert only_l1["total"].item() == pytest.approx(only_l1["l1"].item())
    only_l1["total"].backward()
    assert out["disp"].grad.abs().sum() > 0 and out["log_plan"].grad.abs().sum() == 0


def test_shape_mismatch_is_reported():
    out = fake_outputs()
    with pytest.raises(ValueError, match="disp must have shape"):
        a.AAUformerLoss()(out, torch.zeros(1, 5, 5))
    gt = torch.zeros(out["disp"].shape)
    for name in ("occ", "valid"):
        for shape in (gt.shape[1:], (*gt.shape[:-1], gt.shape[-1] + 1)):
            with pytest.raises(ValueError, match=re.escape(f"{name} must have shape {tuple(gt.shape)}, got")):
                a.AAUformerLoss()(out, gt, **{name: torch.zeros(shape, dtype=torch.bool)})
    with pytest.raises(TypeError, match="occ must be a boolean .*threshold occlusion probabilities"):
        a.AAUformerLoss()(out, gt, occ=torch.full(gt.shape, 0.3))


def test_overfits_a_synthetic_pair():
    """On one pair of known disparity the full loss halves within a bounded number of CPU steps."""
    torch.manual_seed(0)
    pair = synthetic_pair(SyntheticConfig(48, 96, 2.0, 12.0, layers=2), seed=3)

    def image(x):
        return normalize(torch.from_numpy(x).permute(2, 0, 1)[None].float())

    left, right = image(pair["left"]), image(pair["right"])
    disp, occ = torch.from_numpy(pair["disp_left"])[None], torch.from_numpy(pair["occ_left"])[None]
    model = a.build_model("base", embed_dim=16, num_heads=(1, 2, 4, 8), cal_blocks=2)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    criterion = a.AAUformerLoss()
    history = []
    for _ in range(100):
        loss = criterion(model(left, right, stride=2), disp, occ)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(loss.item())
    assert min(history[-5:]) <= 0.5 * history[0], history


def test_no_valid_pixels_give_zero_terms_and_gradients():
    out = fake_outputs()
    disp = torch.full(out["disp"].shape, float("nan"))  # no ground truth anywhere
    loss = a.AAUformerLoss()(out, disp)
    for name in ("rr", "l1_raw", "l1", "occ_bce", "total"):
        assert loss[name].item() == 0, name
    loss["total"].backward()
    for name in ("log_plan", "disp_low", "disp", "occ"):
        assert torch.equal(out[name].grad, torch.zeros_like(out[name])), name


def test_masked_terms_are_means_over_their_pixels():
    out = fake_outputs(w=6)
    disp = torch.full(out["disp"].shape, 2.0)
    disp[..., :3] = float("nan")  # some pixels without ground truth
    only_l1 = a.AAUformerLoss(a.LossWeights(rr=0, l1_raw=0, l1=1, occ_bce=0))
    out["disp"] = out["disp"].detach() + torch.arange(out["disp"].shape[-1]) * 0.05  # |error| < 1: 0.5·e²
    loss = only_l1(out, disp)["l1"].item()
    valid = torch.isfinite(disp) & ~a.occlusion_from_disparity(disp)
    errors = (out["disp"] - 2.0)[valid].double()
    assert loss == pytest.approx((0.5 * errors**2).mean().item(), rel=1e-6)


class _NoHostTensors(torch.utils._python_dispatch.TorchDispatchMode):
    """Raises on any op that takes or makes a CPU tensor (inputs here live on the meta device)."""

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in torch.utils._pytree.tree_leaves((args, kwargs, out)):
            if isinstance(t, torch.Tensor) and t.device.type == "cpu":
                raise AssertionError(f"{func} touched a CPU tensor")
        return out


def test_loss_makes_no_host_tensors():
    """A CPU tensor among device tensors is a host-to-device copy, which a CUDA graph of the
    training step cannot capture (and which synchronises an eager step)."""
    n, h, w, stride = 2, 12, 20, 2
    meta = dict(device="meta")
    outputs = {"disp": torch.rand(n, h, w, **meta), "occ": torch.rand(n, h, w, **meta),
               "disp_low": torch.rand(n, h // stride, w // stride, **meta),
               "log_plan": torch.randn(n, h // stride, w // stride + 1, w // stride + 1, **meta), "stride": stride}
    disp = torch.rand(n, h, w, **meta)
    with _NoHostTensors():
        terms = a.AAUformerLoss()(outputs, disp)
    assert terms["total"].device.type == "meta"


def _relative_response_by_pixel(log_plan, disp, stride):
    """L_rr by its definition, pixel by pixel in float64 (SPEC §3): the low-res ground truth is
    the full-resolution pixel (s·y + ⌊s/2⌋, s·x + ⌊s/2⌋); matched pixels read T linearly
    interpolated at x − d/s, occluded ones the dustbin column."""
    n, h, w1, _ = log_plan.shape
    w = w1 - 1
    occluded = a.occlusion_from_disparity(disp)
    matched_terms, occluded_terms = [], []
    for b in range(n):
        for y in range(h):
            for x in range(w):
                gy, gx = stride * y + stride // 2, stride * x + stride // 2
                if gy >= disp.shape[1] or gx >= disp.shape[2]:
                    continue
                d = float(disp[b, gy, gx])
                if bool(occluded[b, gy, gx]):
                    occluded_terms.append(-log_plan[b, y, x, w])
                elif math.isfinite(d) and d > 0 and x - d / stride >= 0:
                    t = x - d / stride
                    left = min(max(math.floor(t), 0), w - 1)
                    frac = min(max(t - left, 0.0), 1.0)
                    right = min(left + 1, w - 1)
                    matched_terms.append(-torch.logaddexp(log_plan[b, y, x, left] + math.log1p(-frac),
                                                          log_plan[b, y, x, right] + math.log(frac)))
    def mean(terms):
        return torch.stack(terms).mean() if terms else log_plan.sum() * 0

    return mean(matched_terms) + mean(occluded_terms)


def test_relative_response_and_its_plan_gradient_match_the_definition():
    """Random plan and disparities (fractional targets, occlusions, targets past the left edge
    and on the last column, where both taps are one column): L_rr and d L_rr / d log T equal the
    pixel-by-pixel definition in float64."""
    gen = torch.Generator().manual_seed(3)
    n, h, w, stride = 2, 4, 7, 2
    log_plan = torch.randn(n, h, w + 1, w + 1, generator=gen, dtype=torch.float64)
    disp = torch.rand(n, h * stride, w * stride, generator=gen, dtype=torch.float64) * 9 + 0.3
    disp[0, :, -3:] = 0.5  # targets near the last column
    outputs = {"log_plan": log_plan.clone().requires_grad_(), "disp_low": torch.zeros(n, h, w, dtype=torch.float64),
               "disp": torch.zeros(n, h * stride, w * stride, dtype=torch.float64),
               "occ": torch.full((n, h * stride, w * stride), 0.5, dtype=torch.float64), "stride": stride}
    rr = a.AAUformerLoss(a.LossWeights(rr=1, l1_raw=0, l1=0, occ_bce=0))(outputs, disp)["rr"]
    rr.backward()
    expected_plan = log_plan.clone().requires_grad_()
    expected = _relative_response_by_pixel(expected_plan, disp, stride)
    expected.backward()
    torch.testing.assert_close(rr.double(), expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(outputs["log_plan"].grad.double(), expected_plan.grad, rtol=1e-5, atol=1e-6)
    assert expected_plan.grad.abs().sum() > 0


def test_relative_response_backward_makes_one_plan_sized_gradient():
    """The loss reads the plan through one gather, so its backward makes one plan-sized
    gradient (a zero tensor and the scatter into it): the plan's slices, select and two
    gathers made six, and left two alive through the head's backward, the training step's
    peak, until Sinkhorn's backward took them."""
    n, h, w, stride = 1, 6, 16, 2
    outputs = {"log_plan": torch.randn(n, h, w + 1, w + 1).requires_grad_(), "disp_low": torch.zeros(n, h, w),
               "disp": torch.zeros(n, h * stride, w * stride), "occ": torch.full((n, h * stride, w * stride), 0.5),
               "stride": stride}
    disp = torch.rand(n, h * stride, w * stride) * 8 + 0.5
    rr = a.AAUformerLoss(a.LossWeights(rr=1, l1_raw=0, l1=0, occ_bce=0))(outputs, disp)["rr"]
    plan_numel = outputs["log_plan"].numel()

    class PlanSized(torch.utils._python_dispatch.TorchDispatchMode):
        """Storages of the plan's size (or its [.., w, w+1] rows') that ops make."""

        def __init__(self):
            super().__init__()
            self.storages = set()

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            for t in torch.utils._pytree.tree_leaves(out):
                if isinstance(t, torch.Tensor) and t.numel() >= 0.9 * plan_numel and not t._is_view():
                    self.storages.add(t.untyped_storage().data_ptr())
            return out

    with PlanSized() as mode:
        rr.backward()
    assert len(mode.storages) <= 2


def test_the_loss_gives_the_head_plan_a_sparse_gradient():
    """Through the head's PlanGradients the loss's plan gradient is sparse (three entries a
    pixel, no plan-sized tensor made), PlanGradients hands on a dense one, and it equals the
    dense gather's gradient in float64; a plan that did not come through it gets a dense one."""
    from aauformer.head import PlanGradients, sparse_plan_gradient_ok

    gen = torch.Generator().manual_seed(5)
    n, h, w, stride = 2, 4, 9, 2
    base = torch.randn(n, h, w + 1, w + 1, generator=gen, dtype=torch.float64, requires_grad=True)
    disp = torch.rand(n, h * stride, w * stride, generator=gen, dtype=torch.float64) * 9 + 0.3
    disp[1, :, :5] = 0  # some pixels without ground truth

    def rr(log_plan):
        outputs = {"log_plan": log_plan, "disp_low": torch.zeros(n, h, w, dtype=torch.float64),
                   "disp": torch.zeros(n, h * stride, w * stride, dtype=torch.float64),
                   "occ": torch.full((n, h * stride, w * stride), 0.5, dtype=torch.float64), "stride": stride}
        return a.AAUformerLoss(a.LossWeights(rr=1, l1_raw=0, l1=0, occ_bce=0))(outputs, disp)["rr"]

    through = PlanGradients.apply(base)
    assert sparse_plan_gradient_ok(through) and not sparse_plan_gradient_ok(base)
    assert not sparse_plan_gradient_ok(base * 1)
    (at_plan,) = torch.autograd.grad(rr(through), through, retain_graph=True)
    assert at_plan.layout == torch.sparse_coo and at_plan._nnz() <= 3 * n * h * w
    (dense,) = torch.autograd.grad(rr(base), base)
    (got,) = torch.autograd.grad(rr(through), base)
    assert got.layout == torch.strided and dense.layout == torch.strided
    torch.testing.assert_close(got, dense, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(at_plan.to_dense(), dense, rtol=1e-12, atol=1e-12)


def test_the_sparse_plan_gradient_says_nothing_about_invariant_checks(monkeypatch):
    """torch 2.11 warns on every sparse construction without checks, explicit opt-out or not;
    the loss's backward keeps that to itself (the indices are valid by construction)."""
    import aauformer.loss as loss_module
    from aauformer.head import PlanGradients

    real = torch.sparse_coo_tensor

    def warning_constructor(*args, **kwargs):
        warnings.warn(loss_module.SPARSE_CHECKS_WARNING + ". Memory errors (e.g. SEGFAULT) will occur ...", UserWarning)
        return real(*args, **kwargs)

    monkeypatch.setattr(torch, "sparse_coo_tensor", warning_constructor)
    n, h, w, stride = 1, 2, 5, 2
    plan = PlanGradients.apply(torch.randn(n, h, w + 1, w + 1, dtype=torch.float64, requires_grad=True))
    outputs = {"log_plan": plan, "disp_low": torch.zeros(n, h, w, dtype=torch.float64),
               "disp": torch.zeros(n, h * stride, w * stride, dtype=torch.float64),
               "occ": torch.full((n, h * stride, w * stride), 0.5, dtype=torch.float64), "stride": stride}
    disp = torch.rand(n, h * stride, w * stride, dtype=torch.float64) * 4 + 0.3
    loss = a.AAUformerLoss(a.LossWeights(rr=1, l1_raw=0, l1=0, occ_bce=0))(outputs, disp)["rr"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        (grad,) = torch.autograd.grad(loss, plan)
    assert grad.layout == torch.sparse_coo
    assert not [c for c in caught if loss_module.SPARSE_CHECKS_WARNING in str(c.message)]


def test_model_gradients_are_the_same_with_the_sparse_plan_gradient(monkeypatch):
    """The whole training step's parameter gradients do not depend on the loss's sparse plan
    gradient (only the order of a few additions does)."""
    gen = torch.Generator().manual_seed(6)
    left, right = (torch.rand(1, 3, 32, 64, generator=gen) for _ in range(2))
    disp = torch.rand(1, 32, 64, generator=gen) * 10 + 1
    from aauformer.head import sparse_plan_gradient_ok

    grads = {}
    for sparse in (True, False):
        monkeypatch.setattr("aauformer.loss.sparse_plan_gradient_ok", lambda t, sparse=sparse: sparse)
        torch.manual_seed(0)
        model = a.build_model("base")
        outputs = model(left, right, 2)
        assert sparse_plan_gradient_ok(outputs["log_plan"])  # what the unpatched loss asks
        a.AAUformerLoss()(outputs, disp)["total"].backward()
        grads[sparse] = {name: p.grad for name, p in model.named_parameters()}
    for name, g in grads[False].items():
        torch.testing.assert_close(grads[True][name], g, msg=name)


def _small_training_loss():
    """(outputs, total loss) of a small model's training forward, cpp backend, stride 2."""
    gen = torch.Generator().manual_seed(7)
    left, right = (torch.rand(1, 3, 32, 64, generator=gen) for _ in range(2))
    disp = torch.rand(1, 32, 64, generator=gen) * 10 + 1
    torch.manual_seed(0)
    outputs = a.build_model("base", backend="cpp")(left, right, 2)
    return outputs, a.AAUformerLoss()(outputs, disp)["total"]


def test_no_dense_plan_gradient_lives_through_the_head_backward():
    """In the model's backward, no plan-shaped dense tensor is made until the context
    adjustment's convolutions are done (the training step's peak is among them): the loss's
    plan gradient stays sparse until the head's joins it, before Sinkhorn's backward."""
    outputs, loss = _small_training_loss()
    plan_rows = outputs["log_plan"].shape[-2:]

    class Order(torch.utils._python_dispatch.TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.ops = []

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            plan_shaped = any(isinstance(t, torch.Tensor) and t.layout == torch.strided and t.shape[-2:] == plan_rows
                              for t in torch.utils._pytree.tree_leaves(out))
            self.ops.append((str(func), plan_shaped))
            return out

    with Order() as order:
        loss.backward()
    sinkhorn = min(i for i, (name, _) in enumerate(order.ops) if "sinkhorn" in name)
    head_conv = max(i for i, (name, _) in enumerate(order.ops[:sinkhorn]) if name.startswith("aten.convolution_backward"))
    first_plan = min(i for i, (_, plan_shaped) in enumerate(order.ops) if plan_shaped)
    assert head_conv < first_plan < sinkhorn, (head_conv, first_plan, sinkhorn, order.ops[first_plan][0])


def test_the_plan_gradients_meet_in_place():
    """The model's backward allocates one plan-sized tensor: the head's plan gradient, into
    which autograd adds the loss's sparse one (a plan-shaped view there, or a dense loss
    gradient, would make a second). Counted with the profiler's memory events: a dispatch
    mode would itself make autograd's sums out of place."""
    from torch.profiler import ProfilerActivity, profile

    outputs, loss = _small_training_loss()
    plan_bytes = outputs["log_plan"].numel() * outputs["log_plan"].element_size()
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        loss.backward()
    allocations = [e for e in prof.profiler.kineto_results.events() if e.name() == "[memory]" and e.nbytes() == plan_bytes]
    assert len(allocations) == 1, len(allocations)


def test_a_second_order_backward_through_the_sparse_plan_gradient():
    """create_graph: the loss's gather gives a dense, differentiable gradient there, the same
    second derivative as the plain gather's (float64)."""
    from aauformer.head import PlanGradients

    gen = torch.Generator().manual_seed(8)
    n, h, w, stride = 1, 3, 8, 2
    base = torch.randn(n, h, w + 1, w + 1, generator=gen, dtype=torch.float64, requires_grad=True)
    disp = torch.rand(n, h * stride, w * stride, generator=gen, dtype=torch.float64) * 7 + 0.3
    probe = torch.randn(n, h, w + 1, w + 1, generator=gen, dtype=torch.float64)

    def hessian_probe(log_plan):
        outputs = {"log_plan": log_plan, "disp_low": torch.zeros(n, h, w, dtype=torch.float64),
                   "disp": torch.zeros(n, h * stride, w * stride, dtype=torch.float64),
                   "occ": torch.full((n, h * stride, w * stride), 0.5, dtype=torch.float64), "stride": stride}
        rr = a.AAUformerLoss(a.LossWeights(rr=1, l1_raw=0, l1=0, occ_bce=0))(outputs, disp)["rr"]
        (grad,) = torch.autograd.grad(rr, base, create_graph=True)
        return torch.autograd.grad((grad * probe).sum(), base)[0]

    expected = hessian_probe(base * 1)  # (NaN where a tap has weight 0: log 0 inside logaddexp)
    torch.testing.assert_close(hessian_probe(PlanGradients.apply(base)), expected, rtol=1e-12, atol=1e-12,
                               equal_nan=True)
    assert expected.nan_to_num().abs().sum() > 0
