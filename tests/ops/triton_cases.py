"""What the Triton backends' tests share: the devices they run on, NaN-poisoned outputs and a
kernel that must not launch."""
import pytest
import torch


def devices(interpreting: bool) -> list:
    """cpu (the interpreter, on CPU-only machines) and cuda (marked gpu)."""
    return [pytest.param("cpu", marks=pytest.mark.skipif(not interpreting, reason="interpreter runs on CPU-only machines")),
            pytest.param("cuda", marks=pytest.mark.gpu)]


def poison(monkeypatch, module, memory_format: torch.memory_format = torch.contiguous_format) -> None:
    """``module._empty`` allocates NaN-filled buffers from now on, so an unwritten element fails."""
    monkeypatch.setattr(module, "_empty", lambda shape, dtype, device: torch.full(
        shape, float("nan"), dtype=dtype, device=device).contiguous(memory_format=memory_format))


class KernelRefused:
    """Stands in for a Triton kernel that a call must not launch: launching it fails the test."""

    def __getitem__(self, grid):
        raise AssertionError("the kernel was launched")
