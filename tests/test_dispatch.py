"""Backend selection and the fall-back-with-one-warning rule (SPEC §1)."""
import itertools
import warnings

import pytest
import torch

import aau_kernels as ak
from aau_kernels import dispatch


@pytest.fixture
def fake_cpp(monkeypatch):
    """A cpp backend for sinkhorn that records calls and refuses iters > 5."""
    calls = []
    registry = {op: dict(impls) for op, impls in dispatch._registry.items()}
    monkeypatch.setattr(dispatch, "_registry", registry)
    monkeypatch.setattr(dispatch, "_warned", set())

    def fn(scores, phi, *, iters):
        calls.append(iters)
        return torch.zeros(())

    dispatch.register("sinkhorn", "cpp", fn, lambda scores, phi, *, iters: "iters > 5" if iters > 5 else None)
    return calls


@pytest.fixture(autouse=True)
def clean_default(monkeypatch):
    monkeypatch.delenv(dispatch.ENV_VAR, raising=False)
    ak.set_backend(None)
    yield
    ak.set_backend(None)


def test_default_is_auto_and_torch_always_present():
    assert ak.get_backend() == "auto"
    assert "torch" in ak.available_backends()


def test_set_use_and_env(monkeypatch):
    monkeypatch.setenv(dispatch.ENV_VAR, "torch")
    assert ak.get_backend() == "torch"
    ak.set_backend("cpp")
    assert ak.get_backend() == "cpp"
    with ak.use_backend("triton"):
        assert ak.get_backend() == "triton"
    assert ak.get_backend() == "cpp"
    ak.set_backend(None)
    monkeypatch.setenv(dispatch.ENV_VAR, "gpu")
    with pytest.raises(ValueError, match="AAU_BACKEND environment variable must be one of"):
        ak.get_backend()
    with pytest.raises(ValueError, match="backend must be one of"):
        ak.set_backend("cuda")


def test_auto_picks_cpp_on_cpu_when_present(fake_cpp):
    s = torch.randn(1, 2, 2)
    ak.sinkhorn(s, torch.tensor(0.0), iters=3)
    assert fake_cpp == [3]
    with ak.use_backend("torch"):
        assert ak.sinkhorn(s, torch.tensor(0.0), iters=3).shape == (1, 3, 3)
    assert fake_cpp == [3]


def test_unsupported_call_falls_back_with_one_warning(fake_cpp):
    s = torch.randn(1, 2, 2)
    with pytest.warns(RuntimeWarning, match=r"backend 'cpp' cannot serve this call \(iters > 5\); using 'torch'"):
        out = ak.sinkhorn(s, torch.tensor(0.0), iters=6, backend="cpp")
    assert out.shape == (1, 3, 3) and fake_cpp == []
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ak.sinkhorn(s, torch.tensor(0.0), iters=6, backend="cpp")


def test_missing_backend_falls_back(monkeypatch):
    monkeypatch.setattr(dispatch, "_warned", set())
    registry = {op: {"torch": impls["torch"]} for op, impls in dispatch._registry.items()}
    monkeypatch.setattr(dispatch, "_registry", registry)
    with pytest.warns(RuntimeWarning, match="triton backend is not installed"):
        ak.sinkhorn(torch.randn(1, 2, 2), torch.tensor(0.0), backend="triton")


def _fake_ops_package(root, name, cpp_source):
    pkg = root / name
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "cpp.py").write_text(cpp_source)
    return name


def test_an_extension_that_does_not_load_turns_cpp_off_with_one_warning(tmp_path, monkeypatch):
    """A built _C that fails to load (e.g. built against another torch: undefined symbol)."""
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(dispatch, "_extension_error", None)
    so = tmp_path / "_C.cpython-311-x86_64-linux-gnu.so"
    broken = f"raise ImportError('undefined symbol: _ZN5torch', name='_C', path={str(so)!r})\n"
    packages = [_fake_ops_package(tmp_path, f"fake_op_{n}", broken) for n in range(2)]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for package in packages:
            dispatch.load_backends(package)
    messages = [str(w.message) for w in caught if "C++ extension" in str(w.message)]
    assert len(messages) == 1 and "undefined symbol" in messages[0] and "pip install" in messages[0]
    assert "undefined symbol" in dispatch._extension_error


def test_other_import_errors_of_a_backend_propagate(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(dispatch, "_extension_error", None)
    package = _fake_ops_package(tmp_path, "fake_op_bad", "from math import no_such_name\n")
    with pytest.raises(ImportError, match="no_such_name"):
        dispatch.load_backends(package)


def test_direct_launch_only_eagerly_on_plain_tensors_without_autograd():
    """The in-place Triton entries skip their torch.library op only where nothing needs it."""
    pytest.importorskip("triton")
    from torch._subclasses.fake_tensor import FakeTensorMode

    from aau_kernels.triton_common import direct_launch

    x, weight = torch.randn(3), torch.nn.Parameter(torch.randn(3))
    assert not direct_launch(x, weight)  # autograd records the weight's gradient
    assert direct_launch(x, weight.detach())
    with torch.no_grad():
        assert direct_launch(x, weight)
        with FakeTensorMode() as mode:
            assert not direct_launch(mode.from_tensor(x))
    compiled = torch.compile(lambda t: t + 1 if direct_launch(t) else t - 1, backend="eager", fullgraph=True)
    torch.testing.assert_close(compiled(x), x - 1)


_op_names = itertools.count()


def _doubling_op(calls):
    """A FusedOp that doubles its input, each entry recording itself in ``calls``."""
    from aau_kernels.triton_common import FusedOp, call_backward

    def doubling(entry):
        def double(x: torch.Tensor) -> torch.Tensor:
            calls.append(entry)
            return x * 2
        return double

    name = f"double_{next(_op_names)}"  # a fresh op per call: the library keeps registered ops
    op = torch.library.custom_op(f"aau_tests::{name}", mutates_args=())(doubling("op"))
    op.register_fake(lambda x: torch.empty_like(x))
    backward_op = torch.library.custom_op(f"aau_tests::{name}_bwd", mutates_args=())(doubling("backward op"))
    backward_op.register_fake(lambda grad: torch.empty_like(grad))
    fused = FusedOp("Double", op, doubling("launcher"), lambda ctx, inputs, output: calls.append("setup_context"),
                    lambda ctx, grad: call_backward(backward_op, doubling("backward launcher"), grad))
    return fused, getattr(torch.ops.aau_tests, name).default


def test_fused_op_entries():
    """Eager without autograd: the launcher alone; eager with autograd: an autograd.Function
    over it whose backward launches directly and cannot be differentiated again; traced: the
    op and its backward op."""
    pytest.importorskip("triton")
    from torch._subclasses.fake_tensor import FakeTensorMode

    calls = []
    fused, op = _doubling_op(calls)
    x = torch.randn(5)
    with torch.no_grad():
        torch.testing.assert_close(fused(x.requires_grad_()), 2 * x)
    assert calls == ["launcher"]

    calls.clear()
    y = fused(x)
    assert type(y.grad_fn).__name__ == "DoubleBackward"
    g = torch.randn(5)
    (dx,) = torch.autograd.grad(y, x, g)
    torch.testing.assert_close(dx, 2 * g)
    assert calls == ["launcher", "setup_context", "backward launcher"]
    (dx,) = torch.autograd.grad(fused(x), x, g.requires_grad_(), create_graph=True)
    with pytest.raises(RuntimeError, match="marked with @once_differentiable"):
        dx.sum().backward()

    calls.clear()
    with FakeTensorMode() as mode:
        fused(mode.from_tensor(x))
    assert calls == ["setup_context"]  # the op with its fake and its autograd: no launcher
    graphs = []

    def record(gm, example_inputs):
        graphs.append(gm)
        return gm.forward

    # Dynamo's graph holds the op, run eagerly by `record` (its backward then launches
    # directly); AOT autograd traces the backward too, with the backward op in it.
    for backend, expected in ((record, ["op", "backward launcher"]), ("aot_eager", ["op", "backward op"])):
        calls.clear()
        compiled = torch.compile(lambda t: fused(t).sin(), backend=backend, fullgraph=True)
        (dx,) = torch.autograd.grad(compiled(x), x, g.detach())
        torch.testing.assert_close(dx, 2 * g.detach() * torch.cos(2 * x.detach()))
        assert [c for c in calls if c != "setup_context"] == expected  # (tracing runs setup_context on fakes)
    assert op in [n.target for n in graphs[0].graph.nodes]
