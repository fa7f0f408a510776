"""sinkhorn (torch backend) against a per-row numpy float64 loop."""
import pytest
import torch

import aau_kernels as ak

from .naive import naive_sinkhorn


@pytest.mark.parametrize("r,n,m,iters", [(3, 5, 5, 10), (2, 4, 7, 3), (1, 1, 1, 5), (2, 9, 2, 0)])
def test_matches_naive(rng, r, n, m, iters):
    scores = torch.randn(r, n, m, generator=rng, dtype=torch.float64) * 3
    phi = torch.randn((), generator=rng, dtype=torch.float64)
    out = ak.sinkhorn(scores, phi, iters=iters, backend="torch")
    torch.testing.assert_close(out, naive_sinkhorn(scores, phi, iters), rtol=1e-10, atol=1e-10)


def test_real_rows_sum_to_one_with_triangular_mask(rng):
    r, n = 4, 11
    scores = torch.randn(r, n, n, generator=rng) * 4
    scores = scores.masked_fill(torch.ones(n, n, dtype=torch.bool).triu(1), float("-inf"))
    plan = ak.sinkhorn(scores, torch.tensor(0.5), iters=10).exp()
    assert plan.dtype == torch.float32
    torch.testing.assert_close(plan[:, :n].sum(-1), torch.ones(r, n), rtol=1e-5, atol=1e-5)
    assert torch.all(plan[:, :n, :n][:, torch.ones(n, n, dtype=torch.bool).triu(1)] == 0)


def test_all_inf_rows_and_columns_go_to_the_dustbin(rng):
    scores = torch.randn(2, 5, 6, generator=rng, dtype=torch.float64)
    scores[:, 2, :] = float("-inf")
    scores[:, :, 4] = float("-inf")
    scores.requires_grad_(True)
    phi = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)
    out = ak.sinkhorn(scores, phi, iters=10)
    plan = out.exp()
    assert torch.isfinite(out[:, 2, 6]).all() and torch.allclose(plan[:, 2, 6], torch.ones(2, dtype=torch.float64))
    (plan[..., :-1, :-1] * torch.randn(plan[..., :-1, :-1].shape, dtype=torch.float64)).sum().backward()
    assert torch.isfinite(scores.grad).all() and torch.isfinite(phi.grad)


def test_gradcheck(rng):
    scores = torch.randn(2, 3, 4, generator=rng, dtype=torch.float64, requires_grad=True)
    phi = torch.tensor(0.2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda s, p: ak.sinkhorn(s, p, iters=4, backend="torch"), (scores, phi))


def test_inf_equals_very_negative(rng):
    """−inf entries act exactly like a score so low its exp underflows; gradients agree too."""
    base = torch.randn(2, 6, 6, generator=rng, dtype=torch.float64)
    tri = torch.ones(6, 6, dtype=torch.bool).triu(1)
    weights = torch.randn(2, 7, 7, generator=rng, dtype=torch.float64)
    grads = []
    for fill in (float("-inf"), -1e30):
        s = base.masked_fill(tri, fill).requires_grad_(True)
        phi = torch.tensor(-0.4, dtype=torch.float64, requires_grad=True)
        out = ak.sinkhorn(s, phi, iters=6)
        (out.exp() * weights).sum().backward()
        grads.append((out.exp(), s.grad, phi.grad))
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b)


def test_bad_arguments():
    s = torch.randn(2, 3, 3)
    with pytest.raises(ValueError, match="phi must be a scalar"):
        ak.sinkhorn(s, torch.zeros(2))
    with pytest.raises(ValueError, match=r"scores must have shape \[R, n, m\]"):
        ak.sinkhorn(s[0], torch.tensor(0.0))
    with pytest.raises(ValueError, match="iters must be >= 0"):
        ak.sinkhorn(s, torch.tensor(0.0), iters=-1)


def plan_buffer(scores: torch.Tensor) -> torch.Tensor:
    """[R, n+1, m+1] with the scores in [:, :n, :m] and NaN in the last row and column, which
    sinkhorn_ must not read."""
    r, n, m = scores.shape
    plan = torch.full((r, n + 1, m + 1), float("nan"), dtype=scores.dtype, device=scores.device)
    plan[:, :n, :m] = scores
    return plan


@pytest.mark.parametrize("backend", ["torch", "cpp"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_in_place_matches_naive(rng, backend, dtype):
    if backend not in ak.available_backends():
        pytest.skip("the C++ extension is not built")
    scores = torch.randn(3, 6, 5, generator=rng, dtype=torch.float64) * 3
    scores = scores.masked_fill(torch.ones(6, 5, dtype=torch.bool).triu(1), float("-inf"))
    phi = torch.tensor(0.4, dtype=dtype)
    plan = plan_buffer(scores.to(dtype))
    best = torch.full((3, 6), -7)
    with torch.no_grad():
        out = ak.sinkhorn_(plan, phi, iters=7, best=best, backend=backend)
    assert out is plan and plan.dtype == dtype
    tol = 1e-10 if dtype == torch.float64 else 1e-5
    expected = naive_sinkhorn(scores, phi.double(), 7)
    torch.testing.assert_close(plan.double(), expected, rtol=tol, atol=tol)
    assert torch.equal(best, expected[:, :6, :5].argmax(-1))


def test_in_place_bad_arguments():
    plan = torch.randn(2, 4, 5)
    with pytest.raises(TypeError, match="plan must be float32 or float64"):
        ak.sinkhorn_(plan.half(), torch.tensor(0.0))
    with pytest.raises(ValueError, match=r"n, m >= 1"):
        ak.sinkhorn_(plan[:, :1], torch.tensor(0.0))
    with pytest.raises(ValueError, match=r"plan must have shape \[R, n\+1, m\+1\]"):
        ak.sinkhorn_(plan[0], torch.tensor(0.0))
    with pytest.raises(RuntimeError, match="records no gradient"):
        ak.sinkhorn_(plan, torch.tensor(0.0, requires_grad=True))
    with torch.no_grad():
        ak.sinkhorn_(plan, torch.tensor(0.0, requires_grad=True), iters=1)  # fine without autograd
        with pytest.raises(ValueError, match=r"best must have shape \[R, n\] = \[2, 3\]"):
            ak.sinkhorn_(plan, torch.tensor(0.0), best=torch.zeros(2, 4, dtype=torch.int64))
        with pytest.raises(TypeError, match="best must be an int64 tensor, got torch.int32"):
            ak.sinkhorn_(plan, torch.tensor(0.0), best=torch.zeros(2, 3, dtype=torch.int32))
        with pytest.raises(ValueError, match="best must be contiguous"):
            ak.sinkhorn_(plan, torch.tensor(0.0), best=torch.zeros(3, 2, dtype=torch.int64).T)
        with pytest.raises(ValueError, match="best shares memory with plan"):
            alias = torch.tensor([], dtype=torch.int64).set_(plan.untyped_storage(), 0, (2, 3), (3, 1))
            ak.sinkhorn_(plan, torch.tensor(0.0), best=alias)


def test_in_place_refuses_overlapping_or_shared_memory():
    phi = torch.tensor(0.1)
    with torch.no_grad():
        with pytest.raises(ValueError, match="overlapping elements"):
            ak.sinkhorn_(torch.zeros(1, 4, 5).expand(3, 4, 5), phi)
        plan = torch.zeros(2, 4, 5)
        with pytest.raises(ValueError, match="shares memory with phi"):
            ak.sinkhorn_(plan, plan[0, 3, 4])


@pytest.mark.parametrize("backend", ["torch", "cpp", "triton"])
def test_in_place_bumps_the_version_counter(backend):
    """A tensor saved for a backward and then overwritten in place must fail that backward."""
    if backend not in ak.available_backends():
        pytest.skip(f"the {backend} backend is not available")
    x = torch.randn(3, requires_grad=True)
    plan = torch.randn(2, 4, 5)
    y = (plan * x.sum()).sum()  # saves plan
    best = torch.zeros(2, 3, dtype=torch.int64)
    version = best._version
    with torch.no_grad():
        ak.sinkhorn_(plan, torch.tensor(0.1), iters=2, best=best, backend=backend)
    assert best._version > version
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        y.backward()
