"""The same weights give the same model under every backend (issue: drop-in fused model)."""
import pytest
import torch

import aau_kernels as ak
import aauformer as a

FUSED = [b for b in ("cpp", "triton") if b in ak.available_backends()]
TINY = dict(embed_dim=16, num_heads=(1, 2, 4, 8), cal_blocks=2)


def run(model, left, right, stride, weights):
    """Outputs and the gradients of a loss on the transport plan (independent of the argmax)."""
    model.zero_grad()
    out = model(left, right, stride=stride)
    plan = out["log_plan"]
    loss = (torch.where(torch.isfinite(plan), plan, 0) * weights[:, : plan.shape[1], : plan.shape[2], : plan.shape[3]]).sum()
    loss.backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    return out, grads


@pytest.mark.skipif(not FUSED, reason="no fused backend available")
@pytest.mark.parametrize("backend", FUSED)
@pytest.mark.parametrize("stride", [1, 2, 3, 4])
def test_fused_backend_matches_float64_reference(rng, backend, stride):
    """The fused fp32 model against the torch backend run in float64 with the same weights.

    An fp32 torch run is no yardstick: its unrolled Sinkhorn backward alone is off by ~4e-3 of the
    gradient norm in the last blocks, more than the fused backends' own error."""
    torch.manual_seed(0)
    fused = a.build_model("base", backend=backend, **TINY)
    reference = a.build_model("base", backend="torch", **TINY).double()
    reference.load_state_dict(fused.state_dict())
    # Stride 1 on a smaller pair: about the token grid of stride 2 on the larger one, which keeps
    # the Triton interpreter's run short; every stride still sees odd sizes and padding.
    height, width = (17, 23) if stride == 1 else (26, 45)
    left, right = (torch.randn(1, 3, height, width, generator=rng) for _ in range(2))
    weights = torch.randn(1, height, width + 1, width + 1, generator=rng)
    out_ref, grads_ref = run(reference, left.double(), right.double(), stride, weights.double())
    out, grads = run(fused, left, right, stride, weights)
    assert out["log_plan"].dtype == torch.float32 and out_ref["log_plan"].dtype == torch.float64
    torch.testing.assert_close(out["log_plan"].double(), out_ref["log_plan"], rtol=1e-3, atol=1e-3)
    same_argmax = out["log_plan"][..., :-1, :-1].argmax(-1) == out_ref["log_plan"][..., :-1, :-1].argmax(-1)
    assert same_argmax.float().mean() > 0.98
    torch.testing.assert_close(
        out["disp_low"][same_argmax].double(), out_ref["disp_low"][same_argmax], rtol=1e-3, atol=1e-3
    )
    assert grads.keys() == grads_ref.keys()
    for name in grads_ref:
        torch.testing.assert_close(grads[name].double(), grads_ref[name], rtol=2e-3, atol=1e-4, msg=name)


@pytest.mark.skipif(not FUSED, reason="no fused backend available")
@pytest.mark.parametrize("backend", FUSED)
def test_inference_without_autograd_matches_float64_reference(rng, backend):
    """Under no_grad the fused backends write the scores into the plan buffer and run Sinkhorn
    in place (the reference copies): same outputs as the float64 reference."""
    torch.manual_seed(0)
    fused = a.build_model("base", backend=backend, **TINY).eval()
    reference = a.build_model("base", backend="torch", **TINY).double().eval()
    reference.load_state_dict(fused.state_dict())
    left, right = (torch.randn(2, 3, 26, 45, generator=rng) for _ in range(2))
    with torch.no_grad():
        out, out_ref = fused(left, right, stride=3), reference(left.double(), right.double(), stride=3)
    torch.testing.assert_close(out["log_plan"].double(), out_ref["log_plan"], rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(out["disp"].double(), out_ref["disp"], rtol=1e-3, atol=1e-3)


def test_backend_field_does_not_change_the_weights():
    keys = {b: set(a.build_model("base", backend=b, **TINY).state_dict()) for b in ("torch", "cpp", "triton")}
    assert keys["torch"] == keys["cpp"] == keys["triton"]


@pytest.mark.skipif("triton" not in ak.available_backends(), reason="triton backend not available")
def test_compile_sees_custom_ops_without_graph_breaks(rng):
    """torch.compile traces the model as one graph; each fused op appears as one node."""
    torch.manual_seed(0)
    model = a.build_model("base", backend="triton", **TINY).eval()
    left, right = (torch.randn(1, 3, 24, 40, generator=rng) for _ in range(2))
    explanation = torch._dynamo.explain(model)(left, right, 4)
    assert explanation.graph_break_count == 0
    targets = [str(n.target) for g in explanation.graphs for n in g.graph.nodes if n.op == "call_function"]
    assert any("aau_kernels" in t for t in targets)
    mlps = sum(isinstance(m, a.swin.Mlp) for m in model.modules())
    assert mlps == 16 and sum("mlp_triton" in t for t in targets) == mlps  # at these widths each MLP is one node
    with torch.no_grad():
        compiled = torch.compile(model, backend="aot_eager", fullgraph=True)
        torch.testing.assert_close(compiled(left, right, 4)["log_plan"], model(left, right, 4)["log_plan"])


@pytest.mark.gpu
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_triton_matches_torch_full_size_gpu(precision):
    """960×540, stride 3. Tolerances: fp32 (TF32 dots in the kernels) 2e-2 on the log plan;
    bf16 autocast 0.15 on the log plan and agreement of the argmax on 90 % of the pixels."""
    torch.manual_seed(0)
    reference = a.build_model("base", backend="torch").cuda().eval()
    fused = a.build_model("base", backend="triton").cuda().eval()
    fused.load_state_dict(reference.state_dict())
    gen = torch.Generator(device="cuda").manual_seed(1)
    left, right = (torch.randn(1, 3, 540, 960, generator=gen, device="cuda") for _ in range(2))
    with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16, enabled=precision == "bf16"):
        ref = reference(left, right, 3)["log_plan"]
        out = fused(left, right, 3)["log_plan"]
    tol = 2e-2 if precision == "fp32" else 0.15
    finite = torch.isfinite(ref)
    assert torch.equal(finite, torch.isfinite(out))
    err = (out[finite] - ref[finite]).abs().max().item()
    assert err < tol, err
    agree = (out[..., :-1, :-1].argmax(-1) == ref[..., :-1, :-1].argmax(-1)).float().mean().item()
    assert agree > (0.99 if precision == "fp32" else 0.9), agree


@pytest.mark.gpu
def test_compiled_triton_model_gpu():
    torch.manual_seed(0)
    model = a.build_model("base", backend="triton").cuda().eval()
    left, right = (torch.randn(1, 3, 270, 480, device="cuda") for _ in range(2))
    with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16):
        eager = model(left, right, 3)["log_plan"]
        compiled = torch.compile(model, fullgraph=True)(left, right, 3)["log_plan"]
    finite = torch.isfinite(eager)
    assert (compiled[finite] - eager[finite]).abs().max().item() < 0.1


@pytest.mark.gpu
@pytest.mark.skipif(torch.cuda.device_count() < 2, reason="needs two GPUs")
def test_triton_ops_run_on_the_tensors_gpu_not_the_current_one():
    device = torch.device("cuda", 1)
    torch.cuda.set_device(0)
    gen = torch.Generator(device=device).manual_seed(0)
    q, k, v = (torch.randn(1, 9, 11, 2, 16, generator=gen, device=device) for _ in range(3))
    table = torch.randn(169, 2, generator=gen, device=device)
    rq, rk, rv = (torch.randn(3, 2, 21, 16, generator=gen, device=device) for _ in range(3))
    pq, pk = (torch.randn(2, 41, 16, generator=gen, device=device) for _ in range(2))
    scores = torch.randn(3, 20, 20, generator=gen, device=device)
    phi = torch.zeros((), device=device)
    calls = [
        lambda b: ak.window_attention(q, k, v, table, window=7, shift=3, backend=b),
        lambda b: ak.row_attention(rq, rk, rv, pq, pk, mask="lower", backend=b),
        lambda b: ak.sinkhorn(scores, phi, iters=5, backend=b),
    ]
    for call in calls:
        out = call("triton")
        assert out.device == device
        torch.testing.assert_close(out, call("torch"), rtol=2e-3, atol=2e-3)
