"""sinkhorn, triton backend: against the float64 references, forward and gradients.

On a CPU-only machine the kernels run in the Triton interpreter (``cpu`` cases); on a GPU
machine the same cases run on CUDA (``cuda``, marked gpu), plus model-sized and half-precision
checks. Every kernel output is allocated NaN-poisoned, so an element a kernel forgets to write
fails the comparison.
"""
import warnings

import pytest
import torch

import aau_kernels as ak
from aau_kernels import dispatch
from aau_kernels.sinkhorn import reference

from .naive import naive_sinkhorn

tri = pytest.importorskip("aau_kernels.sinkhorn.triton")

DEVICES = [
    pytest.param("cpu", marks=pytest.mark.skipif(not tri.INTERPRETING, reason="interpreter runs on CPU-only machines")),
    pytest.param("cuda", marks=pytest.mark.gpu),
]
# Small strips and tiles: several strips per problem, several column tiles, dead tiles.
SMALL_TILES = dict(STRIP_ELEMS=64, SCORE_TILE=(4, 4))


@pytest.fixture
def poisoned(monkeypatch):
    """Every kernel output starts as NaN (int32 outputs as a bogus column range); counts them."""
    allocations = []

    def empty(shape, dtype, device):
        allocations.append(dtype)
        fill = float("nan") if dtype.is_floating_point else 12345
        return torch.full(shape, fill, dtype=dtype, device=device)

    monkeypatch.setattr(tri, "_empty", empty)
    return allocations


def masked_scores(rng, r, n, m, mask, scale=3.0):
    """N(0, scale²) scores with −inf where ``mask`` says: "lower" keeps j ≤ i (the model's),
    "upper" keeps j ≥ i, "holes" kills two whole rows and two whole columns."""
    s = torch.randn(r, n, m, generator=rng, dtype=torch.float64) * scale
    i = torch.arange(n)[:, None]
    j = torch.arange(m)[None, :]
    if mask == "lower":
        s = s.masked_fill(j > i, float("-inf"))
    elif mask == "upper":
        s = s.masked_fill(j < i, float("-inf"))
    elif mask == "holes":
        s[:, [1, n - 2], :] = float("-inf")
        s[:, :, [0, m // 2]] = float("-inf")
    return s


def reference_grads(scores, phi, iters, grad):
    """log T and the gradients of <log T, grad> w.r.t. scores and phi, float64 autograd."""
    s = scores.detach().double().requires_grad_(True)
    p = phi.detach().double().requires_grad_(True)
    out = reference.sinkhorn(s, p, iters=iters)
    return (out.detach(), *torch.autograd.grad(out, (s, p), grad.double()))


def triton_grads(scores, phi, iters, grad):
    s = scores.detach().requires_grad_(True)
    p = phi.detach().requires_grad_(True)
    out = ak.sinkhorn(s, p, iters=iters, backend="triton")
    return (out.detach(), *torch.autograd.grad(out, (s, p), grad))


def assert_grads_close(ours, ref, rtol=1e-4):
    """Gradients to ``rtol`` of the largest reference entry (float32 vs float64 accumulation)."""
    for a, b in zip(ours, ref):
        torch.testing.assert_close(a.double(), b, rtol=rtol, atol=rtol * max(1.0, b.abs().max().item()))


CASES = [
    # r, n, m, iters, mask, phi, tiles
    (3, 5, 5, 10, "lower", 0.3, {}),
    (2, 4, 7, 3, None, -1.0, {}),
    (2, 1, 1, 5, None, 20.0, {}),
    (2, 2, 9, 10, "lower", -20.0, {}),
    (2, 9, 2, 0, "lower", 0.5, {}),
    (2, 20, 15, 3, "lower", 0.2, SMALL_TILES),
    (1, 17, 11, 1, "upper", -0.7, SMALL_TILES),
    (2, 13, 6, 2, "holes", 1.5, SMALL_TILES),
]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("r,n,m,iters,mask,phi,tiles", CASES)
def test_matches_reference(rng, poisoned, monkeypatch, device, r, n, m, iters, mask, phi, tiles):
    for name, value in tiles.items():
        monkeypatch.setattr(tri, name, value)
    scores = masked_scores(rng, r, n, m, mask)
    phi = torch.tensor(phi, dtype=torch.float64)
    grad = torch.randn(r, n + 1, m + 1, generator=rng, dtype=torch.float64)
    expected = naive_sinkhorn(scores, phi, iters)
    ref = reference_grads(scores.to(device), phi.to(device), iters, grad.to(device))
    ours = triton_grads(scores.float().to(device), phi.float().to(device), iters, grad.float().to(device))
    assert len(poisoned) >= 4  # outputs went through the poisoned allocator
    assert ours[0].dtype == torch.float32 and ours[1].dtype == torch.float32 and ours[2].shape == ()
    torch.testing.assert_close(ours[0].cpu().double(), expected, rtol=1e-5, atol=1e-4)
    assert_grads_close([g.cpu() for g in ours[1:]], [g.cpu() for g in ref[1:]])


@pytest.mark.parametrize("device", DEVICES)
def test_plan_rows_sum_to_one_and_masked_entries_are_zero(rng, poisoned, device):
    r, n = 3, 12
    scores = masked_scores(rng, r, n, n, "lower").float().to(device)
    plan = ak.sinkhorn(scores, torch.tensor(0.5, device=device), iters=10, backend="triton").exp().cpu()
    torch.testing.assert_close(plan[:, :n].sum(-1), torch.ones(r, n), rtol=1e-5, atol=1e-5)
    assert torch.all(plan[:, :n, :n][:, torch.ones(n, n, dtype=torch.bool).triu(1)] == 0)


@pytest.mark.parametrize("device", DEVICES)
def test_dead_rows_and_columns_go_to_the_dustbin_without_nan(rng, poisoned, device):
    r, n, m = 2, 5, 6
    scores = torch.randn(r, n, m, generator=rng)
    scores[:, 2, :] = float("-inf")
    scores[:, :, 4] = float("-inf")
    grad = torch.randn(r, n + 1, m + 1, generator=rng)
    out, d_scores, d_phi = triton_grads(scores.to(device), torch.tensor(0.3, device=device), 10, grad.to(device))
    plan = out.exp().cpu()
    torch.testing.assert_close(plan[:, 2, m], torch.ones(r), rtol=1e-5, atol=1e-5)
    assert torch.all(plan[:, 2, :m] == 0) and torch.all(plan[:, :n, 4] == 0)
    assert torch.isfinite(d_scores).all() and torch.isfinite(d_phi)


@pytest.mark.parametrize("device", DEVICES)
def test_extreme_scores_and_phi(rng, poisoned, device):
    """Scores spread over ~200 nats and |phi| = 20: the linear-domain sums stay finite."""
    for phi in (20.0, -20.0):
        scores = masked_scores(rng, 2, 9, 8, "lower", scale=30.0)
        phi = torch.tensor(phi, dtype=torch.float64)
        grad = torch.randn(2, 10, 9, generator=rng, dtype=torch.float64)
        ref = reference_grads(scores, phi, 10, grad)
        ours = triton_grads(scores.float().to(device), phi.float().to(device), 10, grad.float().to(device))
        ours = [t.cpu() for t in ours]
        assert all(torch.isfinite(t).all() for t in ours[1:])
        torch.testing.assert_close(ours[0].exp().double(), ref[0].exp(), rtol=1e-4, atol=1e-5)
        assert_grads_close(ours[1:], ref[1:], rtol=1e-3)


@pytest.mark.parametrize("device", DEVICES)
def test_phi_gradient_is_deterministic(rng, monkeypatch, device):
    for name, value in SMALL_TILES.items():
        monkeypatch.setattr(tri, name, value)
    scores = masked_scores(rng, 2, 14, 9, "lower").float().to(device)
    phi = torch.tensor(-0.3, device=device)
    grad = torch.randn(2, 15, 10, generator=rng).to(device)
    first = triton_grads(scores, phi, 4, grad)
    second = triton_grads(scores, phi, 4, grad)
    for a, b in zip(first, second):
        assert torch.equal(a, b)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_scores_are_read_as_float32(rng, poisoned, device, dtype):
    scores = masked_scores(rng, 2, 6, 7, "lower").to(dtype)
    phi = torch.tensor(0.4)
    grad = torch.randn(2, 7, 8, generator=rng)
    ref = reference_grads(scores, phi, 3, grad)  # the same rounded scores, in float64
    ours = triton_grads(scores.to(device), phi.to(device), 3, grad.to(device))
    assert ours[0].dtype == torch.float32 and ours[1].dtype == dtype
    torch.testing.assert_close(ours[0].cpu().double(), ref[0], rtol=1e-5, atol=1e-4)
    # d scores is rounded to the scores' dtype once
    assert_grads_close([ours[1].cpu().float()], [ref[1].to(dtype).double()], rtol=1e-2)
    assert_grads_close([ours[2].cpu()], [ref[2]])


@pytest.mark.parametrize("device", DEVICES)
def test_non_contiguous_scores(rng, poisoned, device):
    base = masked_scores(rng, 2, 9, 12, "lower").float()
    scores = base.transpose(1, 2)[:, 1:, ::2].to(device)  # [2, 11, 5], strides (108, 1, 24)
    grad = torch.randn(2, 12, 6, generator=rng)
    ref = reference_grads(scores.cpu(), torch.tensor(0.2), 3, grad)
    ours = triton_grads(scores, torch.tensor(0.2, device=device), 3, grad.to(device))
    torch.testing.assert_close(ours[0].cpu().double(), ref[0], rtol=1e-5, atol=1e-4)
    assert_grads_close([g.cpu() for g in ours[1:]], ref[1:])


@pytest.mark.parametrize("device", DEVICES)
def test_backward_keeps_the_plan_not_the_scores(rng, device):
    """Autograd keeps log T (which the caller holds anyway) and the potentials, not the scores."""
    scores = masked_scores(rng, 2, 6, 7, "lower").float().to(device).requires_grad_(True)
    saved = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t) or t, lambda t: t):
        log_plan = ak.sinkhorn(scores, torch.tensor(0.3, device=device), iters=3, backend="triton")
    storages = {t.untyped_storage().data_ptr() for t in saved}
    assert log_plan.untyped_storage().data_ptr() in storages
    assert scores.untyped_storage().data_ptr() not in storages
    log_plan = ak.sinkhorn(scores, torch.tensor(0.3, device=device), iters=3, backend="triton")
    with torch.no_grad():
        log_plan.add_(1.0)  # the saved plan changed: the backward must refuse it
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        log_plan.sum().backward()


@pytest.mark.parametrize("device", DEVICES)
def test_registration_opcheck_and_compile(rng, device):
    scores = masked_scores(rng, 2, 4, 5, "lower").float().to(device).requires_grad_(True)
    phi = torch.tensor(0.1, device=device, requires_grad=True)
    torch.library.opcheck(tri.sinkhorn_fwd, (scores, phi, 2))
    log_plan, u, v, live = tri.sinkhorn_fwd(scores, phi, 2)
    assert log_plan.requires_grad and not (u.requires_grad or v.requires_grad or live.requires_grad)
    grad = torch.randn(log_plan.shape, generator=rng).to(device)
    torch.library.opcheck(tri.sinkhorn_bwd, (grad, log_plan.detach(), phi.detach(), u, v, live, 2, scores.dtype))

    def loss(s, p):
        return (ak.sinkhorn(s, p, iters=2, backend="triton").exp() * grad).sum()

    compiled = torch.compile(loss, backend="aot_eager", fullgraph=True)
    eager_grads = torch.autograd.grad(loss(scores, phi), (scores, phi))
    compiled_grads = torch.autograd.grad(compiled(scores, phi), (scores, phi))
    for a, b in zip(eager_grads, compiled_grads):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("r,n,m,iters,mask,phi,tiles", [CASES[0], CASES[4], CASES[5], CASES[7]])
def test_in_place_matches_reference(rng, poisoned, monkeypatch, device, r, n, m, iters, mask, phi, tiles):
    """sinkhorn_ on a plan whose last row and column are NaN (not read), contiguous and as a
    strided view of a larger buffer; the rows' argmax, into a poisoned buffer, equal to
    torch's of the written plan (dead rows, all −inf, included: the first column), nothing
    written past it."""
    for name, value in tiles.items():
        monkeypatch.setattr(tri, name, value)
    scores = masked_scores(rng, r, n, m, mask)
    phi = torch.tensor(phi)
    expected = naive_sinkhorn(scores, phi.double(), iters)
    big = torch.full((r, n + 3, m + 4), float("nan"), device=device)
    for plan in (torch.full((r, n + 1, m + 1), float("nan"), device=device), big[:, 1 : n + 2, 2 : m + 3]):
        plan[:, :n, :m] = scores.float().to(device)
        guarded = torch.full((r * n + 8,), -7, dtype=torch.int64, device=device)
        best = guarded[: r * n].view(r, n)
        with torch.no_grad():
            assert ak.sinkhorn_(plan, phi.to(device), iters=iters, best=best, backend="triton") is plan
        torch.testing.assert_close(plan.cpu().double(), expected, rtol=1e-5, atol=1e-4)
        assert torch.equal(best, plan[:, :n, :m].argmax(-1)) and (guarded[r * n :] == -7).all()
    assert torch.isnan(big[:, 0]).all() and torch.isnan(big[:, :, :2]).all() and torch.isnan(big[:, :, -1]).all()


# r, n, m, iters, mask, phi: at 64-element strips 6, 5 and 4 strips of 4 rows a problem (the
# last case's last strip holds the dustbin row alone).
SPLIT_CASES = [
    (2, 23, 9, 4, "lower", 0.3),
    (1, 17, 11, 3, "upper", -0.7),
    (2, 12, 9, 2, "holes", 1.5),
]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("r,n,m,iters,mask,phi", SPLIT_CASES)
def test_forward_split_over_programs(rng, poisoned, monkeypatch, device, r, n, m, iters, mask, phi):
    """One program a problem, a few (2 strips each, the last program's run shorter when the
    count is odd) and one a strip, out of place and in place: log T against the float64
    formula, the saved potentials against the unsplit run's (float32 rounding: the column sums
    add in another order) and the live ranges equal."""
    monkeypatch.setattr(tri, "STRIP_ELEMS", 64)
    scores = masked_scores(rng, r, n, m, mask)
    expected = naive_sinkhorn(scores, phi, iters)
    phi = torch.tensor(phi, device=device)
    num_strips = -(-(n + 1) // tri._blocks(n, m)[0])
    assert num_strips >= 4
    saved = {}
    for strips in (num_strips, 2, 1):
        monkeypatch.setattr(tri, "_strips_per_program", lambda r, num_strips, device: strips)
        log_plan, *saved[strips] = tri.sinkhorn_fwd(scores.float().to(device), phi, iters)
        plan = torch.full((r, n + 1, m + 1), float("nan"), device=device)
        plan[:, :n, :m] = scores.float().to(device)
        guarded = torch.full((r * n + 8,), -7, dtype=torch.int64, device=device)
        best = guarded[: r * n].view(r, n)
        with torch.no_grad():
            ak.sinkhorn_(plan, phi, iters=iters, best=best, backend="triton")
        for out in (log_plan, plan):
            torch.testing.assert_close(out.cpu().double(), expected, rtol=1e-5, atol=1e-4)
        assert torch.equal(best, plan[:, :n, :m].argmax(-1)) and (guarded[r * n :] == -7).all()
    u, v, live = saved[num_strips]
    for split_u, split_v, split_live in saved.values():
        torch.testing.assert_close(split_u, u, rtol=1e-6, atol=1e-5)
        torch.testing.assert_close(split_v, v, rtol=1e-6, atol=1e-5)
        assert torch.equal(split_live, live)


def test_forward_programs_fill_the_gpu_with_at_most_one_a_strip(monkeypatch):
    cpu = torch.device("cpu")  # counted as 132 SMs
    assert tri.FORWARD_PROGRAMS_PER_SM == 8
    assert tri._strips_per_program(270, 121, cpu) == 31  # stride 2: 4 programs a problem
    assert tri._strips_per_program(2, 121, cpu) == 1  # few problems: one program a strip
    assert tri._strips_per_program(4000, 121, cpu) == 121  # many: one program a problem
    monkeypatch.setattr(tri, "FORWARD_PROGRAMS_PER_SM", 16)
    assert tri._strips_per_program(270, 121, cpu) == 16  # ⌈121 / 8⌉


@pytest.mark.parametrize("device", DEVICES)
def test_in_place_opcheck_and_compile(rng, device):
    scores = masked_scores(rng, 2, 4, 5, "lower").float().to(device)
    plan = torch.zeros(2, 5, 6, device=device)
    plan[:, :4, :5] = scores
    phi = torch.tensor(0.1, device=device)
    torch.library.opcheck(tri.sinkhorn_inplace, (plan.clone(), phi, 2, None))
    torch.library.opcheck(tri.sinkhorn_inplace, (plan.clone(), phi, 2, torch.zeros(2, 4, dtype=torch.int64,
                                                                                       device=device)))

    def transport(s, p):
        buffer = s.new_zeros(s.shape[0], s.shape[1] + 1, s.shape[2] + 1)
        buffer[:, :-1, :-1] = s * 1.5
        best = torch.empty(s.shape[:2], dtype=torch.int64, device=s.device)
        return ak.sinkhorn_(buffer, p, iters=2, best=best, backend="triton").exp(), best

    with torch.no_grad():
        compiled = torch.compile(transport, backend="aot_eager", fullgraph=True)
        torch.testing.assert_close(compiled(scores, phi), transport(scores, phi))


def test_unsupported_calls_fall_back_with_one_warning(rng, monkeypatch):
    monkeypatch.setattr(dispatch, "_warned", set())
    monkeypatch.setattr(tri, "INTERPRETING", True)  # CPU tensors pass the device check
    scores = torch.randn(2, 3, 4, generator=rng, dtype=torch.float64)
    phi = torch.tensor(0.2, dtype=torch.float64)
    with pytest.warns(RuntimeWarning, match=r"backend 'triton' cannot serve this call \(float64 scores"):
        out = ak.sinkhorn(scores, phi, iters=3, backend="triton")
    torch.testing.assert_close(out, reference.sinkhorn(scores, phi, iters=3))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ak.sinkhorn(scores, phi, iters=3, backend="triton")
    monkeypatch.setattr(tri, "INTERPRETING", False)
    with pytest.warns(RuntimeWarning, match="scores on cpu"):
        ak.sinkhorn(scores.float(), phi, iters=3, backend="triton")
    monkeypatch.setattr(tri, "INTERPRETING", True)
    monkeypatch.setattr(tri, "MAX_COLUMNS", 4)  # refused before any kernel runs
    with pytest.warns(RuntimeWarning, match="m \\+ 1 = 5 columns > 4"):
        ak.sinkhorn(scores.float(), phi, iters=3, backend="triton")
    plan = torch.zeros(2, 4, 5, dtype=torch.float64)
    plan[:, :3, :4] = scores
    with pytest.warns(RuntimeWarning, match=r"sinkhorn_: backend 'triton' cannot serve this call \(torch.float64 plan"):
        with torch.no_grad():
            ak.sinkhorn_(plan, phi, iters=3, backend="triton")
    torch.testing.assert_close(plan, reference.sinkhorn(scores, phi, iters=3))


# Model shapes (960×540 at strides 3, 2, 1) with fewer rows, the lower-triangular mask.
@pytest.mark.gpu
@pytest.mark.parametrize("r,n", [(4, 320), (4, 480), (2, 960)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_model_shapes_gpu(rng, poisoned, r, n, dtype):
    scores = masked_scores(rng, r, n, n, "lower").to(dtype)
    phi = torch.tensor(0.7)
    grad = torch.randn(r, n + 1, n + 1, generator=rng)
    ref = reference_grads(scores.cuda(), phi.cuda(), 10, grad.cuda())
    ours = triton_grads(scores.cuda(), phi.cuda(), 10, grad.cuda())
    torch.testing.assert_close(ours[0].double(), ref[0], rtol=1e-5, atol=2e-4)
    d_scores_ref = ref[1] if dtype == torch.float32 else ref[1].to(dtype).double()
    assert_grads_close([ours[1].float()], [d_scores_ref], rtol=1e-4 if dtype == torch.float32 else 1e-2)
    assert_grads_close([ours[2]], [ref[2]], rtol=1e-3)


@pytest.mark.gpu
def test_inductor_compile_gpu(rng):
    scores = masked_scores(rng, 3, 64, 64, "lower").float().cuda().requires_grad_(True)
    phi = torch.tensor(0.1, device="cuda", requires_grad=True)

    def loss(s, p):
        return ak.sinkhorn(s * 1.5, p, iters=10).exp()[:, :, :-1].square().sum()

    compiled = torch.compile(loss, fullgraph=True)
    eager_grads = torch.autograd.grad(loss(scores, phi), (scores, phi))
    compiled_grads = torch.autograd.grad(compiled(scores, phi), (scores, phi))
    for a, b in zip(eager_grads, compiled_grads):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
