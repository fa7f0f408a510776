"""CUDA graphs: inference replayed with one capture per input size, stride and precision, and
the training step before the optimizer replayed from one capture.

At 960×540 the fused model's eager forward is bound by the host (issuing its ~800 kernels takes
longer than the GPU needs to run them); a graph captured once is replayed with one launch.
"""
from __future__ import annotations

import contextlib
from collections import OrderedDict
from typing import Callable, Iterable, Optional

import torch
import torch.nn as nn

import aau_kernels as ak


class CudaGraphForward:
    """``runner(left, right, stride, image_rows)`` = ``model(...)`` under ``torch.no_grad()``,
    replayed from a CUDA graph captured at the first call with that key (input shape and dtype,
    stride, ``image_rows``, the ambient CUDA autocast dtype, the process default backend). Returns
    fresh tensors (copies of the graph's outputs), so results of earlier calls stay valid;
    ``outputs`` names the entries of the model's output dict to return (default: all; the
    transport plan is the large one).

    Each captured graph keeps its own memory (about one forward's activations); at most
    ``max_graphs`` are kept, the least recently used dropped first — images of ever new sizes
    are recaptured every time (three forwards' work each) and run faster eagerly. The model's
    weights must not be replaced while graphs are held (in-place updates are seen; new parameter
    tensors are not): call :meth:`clear` after loading other weights.
    """

    def __init__(self, model: nn.Module, max_graphs: int = 2, warmup: int = 2, outputs: Optional[tuple] = None):
        device = next(model.parameters()).device
        if device.type != "cuda":
            raise ValueError(f"CUDA graphs need a model on a CUDA device, this one is on {device}")
        if max_graphs < 1 or warmup < 1:
            raise ValueError(f"max_graphs and warmup must be at least 1, got {max_graphs} and {warmup}")
        self.model, self.device, self.max_graphs, self.warmup = model, device, max_graphs, warmup
        self.outputs = outputs
        self._graphs: OrderedDict[tuple, tuple] = OrderedDict()
        self.captures = 0

    def clear(self) -> None:
        self._graphs.clear()

    def __call__(self, left: torch.Tensor, right: torch.Tensor, stride: Optional[int] = None,
                 image_rows: Optional[tuple[int, int]] = None) -> dict:
        if left.device != self.device or right.device != self.device:
            raise ValueError(f"inputs are on {left.device} and {right.device}, the model on {self.device}")
        if left.shape != right.shape or left.dtype != right.dtype:
            raise ValueError(f"left is {tuple(left.shape)} {left.dtype} but right is {tuple(right.shape)} {right.dtype}")
        amp = torch.get_autocast_dtype("cuda") if torch.is_autocast_enabled("cuda") else None
        key = (tuple(left.shape), left.dtype, stride, image_rows, amp, ak.get_backend())
        with torch.cuda.device(self.device):
            if key not in self._graphs:
                captured = self._capture(left, right, stride, image_rows, amp)
                while len(self._graphs) >= self.max_graphs:
                    self._graphs.popitem(last=False)
                self._graphs[key] = captured
            self._graphs.move_to_end(key)
            graph, static_left, static_right, outputs = self._graphs[key]
            static_left.copy_(left)
            static_right.copy_(right)
            graph.replay()
        return {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in outputs.items()
                if self.outputs is None or k in self.outputs}

    def _capture(self, left, right, stride, image_rows, amp):
        static_left, static_right = left.clone(), right.clone()

        # Autocast's weight-cast cache would free, on leaving the context, casts the graph reads.
        precision = contextlib.nullcontext() if amp is None else torch.autocast("cuda", amp, cache_enabled=False)

        def forward():
            with torch.no_grad(), precision:
                return self.model(static_left, static_right, stride, image_rows)

        side = torch.cuda.Stream(self.device)
        side.wait_stream(torch.cuda.current_stream(self.device))
        with torch.cuda.stream(side):
            for _ in range(self.warmup):  # kernels compiled, library workspaces allocated
                forward()
        torch.cuda.current_stream(self.device).wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        # thread_local: CUDA calls of other threads (a data loader's pinning thread) do not break the capture.
        with torch.cuda.graph(graph, capture_error_mode="thread_local"):
            outputs = forward()
        self.captures += 1
        return graph, static_left, static_right, outputs


class CudaGraphTrainStep:
    """``runner(batch)`` = ``fn(batch)`` for the part of a training step before the optimizer's
    (forward, loss, backward, and what only reads or rescales the gradients, such as clipping),
    replayed from a CUDA graph captured at call ``warmup + 1``; the optimizer steps eagerly
    after it. ``batch``: a dict of tensors whose keys, shapes and dtypes stay those of the first
    call (fixed-size crops). In the eager fused step, issuing a few thousand small kernels costs
    the host more time than the GPU needs to run them.

    The first ``warmup`` calls run eagerly on a side stream (kernels compiled, library
    workspaces allocated) and are real steps. Before each of them, and before the capture, the
    parameters' gradients are set to None; the captured backward then writes them into the
    graph's memory, and each replay overwrites them there (gradients reset in between are put
    back before the replay). After a replay, ``fn``'s output is the graph's own tensors,
    overwritten by the next call. ``fn`` must not synchronise with the host (no ``.item()``);
    autocast inside it needs ``cache_enabled=False`` (its weight-cast cache would free, on
    leaving the context, casts the graph reads). ``params`` must hold every leaf that ``fn``'s
    backward reaches (a leaf outside it that has a gradient at the capture would accumulate
    into it on every replay)."""

    def __init__(self, fn: Callable[[dict], object], params: Iterable[torch.Tensor], warmup: int = 2):
        self.fn, self.params = fn, list(params)
        devices = {p.device for p in self.params}
        if len(devices) != 1 or next(iter(devices)).type != "cuda":
            raise ValueError(f"CUDA graphs need parameters on one CUDA device, got {sorted(map(str, devices))}")
        if warmup < 1:
            raise ValueError(f"warmup must be at least 1, got {warmup}")
        self.device, self.warmup, self.calls = devices.pop(), warmup, 0
        self._graph = self._static = self._grads = self._output = self._side = None

    @property
    def captured(self) -> bool:
        return self._graph is not None

    def __call__(self, batch: dict) -> object:
        self.calls += 1
        if self._graph is not None:
            self._check(batch)
            for key, t in batch.items():
                self._static[key].copy_(t, non_blocking=True)
            for p, grad in zip(self.params, self._grads):
                if p.grad is not grad:
                    p.grad = grad
            self._graph.replay()
            return self._output
        for p in self.params:
            p.grad = None
        current = torch.cuda.current_stream(self.device)
        if self.calls <= self.warmup:
            self._side = self._side or torch.cuda.Stream(self.device)
            self._side.wait_stream(current)
            with torch.cuda.stream(self._side):
                output = self.fn(batch)
            current.wait_stream(self._side)
            return output
        self._static = {key: t.clone() for key, t in batch.items()}
        graph = torch.cuda.CUDAGraph()
        # On the warm-ups' stream: a caller still holding a warm-up's loss keeps its autograd
        # graph, whose gradient-accumulation nodes then run on the stream they were made on.
        # thread_local: a data loader's pinning thread may make CUDA calls meanwhile.
        self._side.wait_stream(current)
        with torch.cuda.graph(graph, stream=self._side, capture_error_mode="thread_local"):
            self._output = self.fn(self._static)
        current.wait_stream(self._side)
        self._graph, self._grads = graph, [p.grad for p in self.params]
        graph.replay()  # a capture records the step without running it
        return self._output

    def _check(self, batch: dict) -> None:
        if batch.keys() != self._static.keys():
            raise ValueError(f"the batch has keys {sorted(batch)}, the captured step {sorted(self._static)}")
        for key, t in batch.items():
            static = self._static[key]
            if t.shape != static.shape or t.dtype != static.dtype:
                raise ValueError(f"batch[{key!r}] is {tuple(t.shape)} {t.dtype}, the captured step's "
                                 f"{tuple(static.shape)} {static.dtype}: a CUDA graph replays one input size "
                                 "(crop the images to one size)")
