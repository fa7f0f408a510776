import os

import pytest
import torch

# Without a GPU the Triton kernels run in the interpreter on CPU tensors; the variable must be
# set before any kernel is decorated, i.e. before aau_kernels is imported.
if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def rng():
    """A fresh generator per test: new random inputs on every run, printed seed on failure."""
    seed = torch.randint(0, 2**31 - 1, ()).item()
    print(f"seed {seed}")
    return torch.Generator().manual_seed(seed)
