import pytest
import torch


@pytest.fixture
def ieee_float32():
    """float32 products without TF32, ours and cuBLAS's (a caller may have turned it on; the
    setting is a property that monkeypatch cannot restore)."""
    saved = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32 = saved
