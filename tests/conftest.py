import os

import pytest
import torch

# Without a GPU the Triton kernels run in the interpreter on CPU tensors; the variable must be
# set before any kernel is decorated, i.e. before aau_kernels is imported.
if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

# Under pytest-xdist each worker gets one intra-op thread: two workers on two cores, each with
# torch's default pool, oversubscribe the cores and slow the threaded tests many times over.
if "PYTEST_XDIST_WORKER" in os.environ:
    torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True, scope="session")
def interpreter_loop_bounds():
    """Triton 3.6's interpreter converts a loop bound computed in a kernel with int() of a
    one-element array, which numpy >= 2.4 rejects (3.9 keeps scalars 0-d). Convert through a
    flat view instead; compiled kernels are not affected."""
    try:
        from triton.runtime import interpreter
    except ImportError:
        interpreter = None
    if torch.cuda.is_available() or not hasattr(interpreter, "_patch_lang_tensor"):
        yield
        return
    original = interpreter._patch_lang_tensor

    def patched(tensor, scope):
        original(tensor, scope)
        scope.set_attr(tensor, "__index__", lambda self: int(self.handle.data.reshape(-1)[0]))

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(interpreter, "_patch_lang_tensor", patched)
        yield


@pytest.fixture
def rng():
    """A fresh generator per test: new random inputs on every run, printed seed on failure."""
    seed = torch.randint(0, 2**31 - 1, ()).item()
    print(f"seed {seed}")
    return torch.Generator().manual_seed(seed)
