"""Where a training step's peak GPU memory sits: the op that reaches it and the tensors alive then.

A ``TorchDispatchMode`` sees every op of the step, forward and backward (the autograd engine
carries the mode into its thread; recomputed forwards run inside the backward), reads the
allocator's peak after each one and tags each fresh output allocation with the op, module and
autograd node that made it. A first traced step finds the op during which the peak is reached;
a second, identical one takes a snapshot of the allocator right after that op and lists its
live blocks (``torch.cuda.memory._snapshot``) by their tag. The step is bench/model.py's
training rows' (``training_step_fn``): forward, loss, backward, AdamW, bf16 autocast, batch 1; the peak above what was
allocated before the step counts the step's gradients (none are held between steps). The mode
itself changes one thing: under any dispatch mode autograd sums gradients out of place (a mode
makes every tensor count as a subclass), so where two gradients of one tensor meet the trace
shows an allocation an untraced step does not make.

    python bench/memory_peak.py --backends triton torch --out DIR   # stride 3, 384×768
    python bench/memory_peak.py --cuda-graph --out DIR               # the graphed step's capture
"""
from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import RESULTS, environment, markdown_table  # noqa: E402
from bench.model import build, training_step_fn  # noqa: E402

MB = 2**20
BEFORE = ("(allocated before the step)", "", "", "", "")
INSIDE = ("(inside an op: not one of its outputs)", "", "", "", "")


class PeakTracer(TorchDispatchMode):
    """Counts ops, follows ``max_memory_allocated`` and tags fresh output storages.

    ``stop_at``: after that op, ``snapshot`` holds the allocator's blocks, ``allocated_then``
    what was allocated and ``owner_then`` the tags as they stood (later ops reuse addresses,
    often with the same size, so the tags at the end of the step would name the wrong tensors)."""

    def __init__(self, module_path: list[str], stop_at: int | None = None):
        super().__init__()
        self.module_path, self.stop_at = module_path, stop_at
        self.phase = "forward"
        self.phase_starts = {"forward": 1}  # phase -> index of its first op
        self.phase_peaks: dict[str, int] = {}  # phase -> the allocator's peak during its ops
        self.index = 0
        self.peak, self.peak_op = 0, None
        self.owner: dict[int, tuple] = {}
        self.snapshot = self.allocated_then = self.owner_then = self.stop_op = None

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        self.index += 1
        node = torch._C._current_autograd_node()
        where = (self.phase, self.module_path[-1] if self.module_path else "", node.name() if node is not None else "", str(func))
        inputs = {t.untyped_storage().data_ptr() for t in tree_flatten((args, kwargs))[0] if _strided(t)}
        for t in tree_flatten(out)[0]:
            if _strided(t) and t.is_cuda:
                ptr = t.untyped_storage().data_ptr()
                if ptr not in inputs:  # a view or an in-place result keeps its first tag
                    self.owner[ptr] = ((*where, f"{tuple(t.shape)} {str(t.dtype).removeprefix('torch.')}"),
                                       t.untyped_storage().nbytes())
        peak = self._note_peak()
        if peak > self.peak:
            self.peak, self.peak_op = peak, (self.index, *where)
        if self.index == self.stop_at:
            self.allocated_then = torch.cuda.memory_allocated()
            self.snapshot = torch.cuda.memory._snapshot()
            self.owner_then = dict(self.owner)
            self.stop_op = (self.index, *where)
        return out

    def _note_peak(self) -> int:
        """The allocator's peak since the phase began, kept as that phase's."""
        peak = torch.cuda.max_memory_allocated()
        self.phase_peaks[self.phase] = max(self.phase_peaks.get(self.phase, 0), peak)
        return peak

    def enter_phase(self, phase: str) -> None:
        """Starts ``phase`` after the last op; each phase then has its own peak (the step's is
        their maximum). A peak reached between ops, after the last one's reading, counts too."""
        peak = self._note_peak()
        if peak > self.peak:
            self.peak, self.peak_op = peak, (self.index, self.phase, "", "", f"(between ops, before {phase})")
        self.phase, self.phase_starts[phase] = phase, self.index + 1
        torch.cuda.reset_peak_memory_stats()


def _strided(t) -> bool:
    """A tensor with one storage (sparse ones have none)."""
    return isinstance(t, torch.Tensor) and t.layout == torch.strided


def module_path_hooks(model: torch.nn.Module, path: list[str]):
    """Forward hooks that keep ``path`` = the names of the modules being run, outermost first."""
    def enter(name):
        return lambda module, args: path.append(name)

    def leave(module, args, output):
        path.pop()  # (a hook that returns something replaces the output)

    # always_call: a recomputation that stops early (non-reentrant checkpointing) leaves by an exception
    return [hook for name, module in model.named_modules() if name
            for hook in (module.register_forward_pre_hook(enter(name)),
                         module.register_forward_hook(leave, always_call=True))]


def live_blocks(snapshot: dict) -> list[tuple[int, int, int]]:
    """(address, size, requested size) of every allocated block of the snapshot."""
    blocks = []
    for segment in snapshot["segments"]:
        address = segment["address"]
        for block in segment["blocks"]:
            if block["state"] == "active_allocated":
                blocks.append((block.get("address", address), block["size"], block.get("requested_size", 0)))
            address += block["size"]
    return blocks


def trace(backend: str, stride: int, h: int, w: int, graphed: bool = False) -> dict:
    """``graphed``: the step of ``aauformer train --cuda_graph``; the traced step is the capture
    (two eager warm-ups first, a fresh graph for each trace)."""
    model = build(backend).train()
    path: list[str] = []
    hooks = module_path_hooks(model, path)
    current: dict = {"tracer": None}

    def set_phase(phase):
        if current["tracer"] is not None:
            current["tracer"].enter_phase(phase)

    def make_step():
        step = training_step_fn(model, stride, h, w, "bf16", graphed=graphed, on_phase=set_phase)
        for _ in range(2 if graphed else 1):  # JIT, AdamW's states; the graph's warm-ups
            step()
        return step

    def traced(stop_at=None):
        step = make_step()
        torch.cuda.synchronize()
        before = {address for address, _, _ in live_blocks(torch.cuda.memory._snapshot())}
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        tracer = current["tracer"] = PeakTracer(path, stop_at)
        with tracer:
            step()
        torch.cuda.synchronize()
        current["tracer"] = None
        return tracer, base, before

    try:
        first, base, _ = traced()
        second, _, before = traced(stop_at=first.peak_op[0])
    finally:
        for handle in hooks:
            handle.remove()

    if second.snapshot is None:
        raise RuntimeError(f"the second traced step ran {second.index} ops and never reached the first's peak op "
                           f"{first.peak_op[0]}: the two steps differ")
    groups = collections.defaultdict(lambda: [0, 0])
    for address, size, requested in live_blocks(second.snapshot):
        key, nbytes = second.owner_then.get(address, (BEFORE if address in before else INSIDE, None))
        if nbytes is not None and nbytes != requested:  # the tagged output was freed, the address reused
            key = INSIDE
        groups[key][0] += 1
        groups[key][1] += size
    rows = [dict(phase=k[0], module=k[1], autograd_node=k[2], op=k[3], tensor=k[4],
                 blocks=n, mb=round(size / MB, 1)) for k, (n, size) in groups.items()]
    rows.sort(key=lambda r: -r["mb"])
    peak_op = dict(zip(("index", "phase", "module", "autograd_node", "op"), first.peak_op))
    return dict(backend=backend, stride=stride, crop=f"{h}x{w}", graphed=graphed, base_mb=round(base / MB, 1),
                peak_mb=round(first.peak / MB, 1), peak_extra_mb=round((first.peak - base) / MB, 1),
                ops=first.index, phase_starts=first.phase_starts,
                phase_peaks_extra_mb={k: round((v - base) / MB, 1) for k, v in first.phase_peaks.items()}, peak_op=peak_op,
                same_op_in_second_step=second.stop_op is not None and second.stop_op[1:] == first.peak_op[1:],
                allocated_after_peak_op_mb=round(second.allocated_then / MB, 1), live=rows)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backends", nargs="+", default=["triton", "torch"])
    parser.add_argument("--stride", type=int, default=3)
    parser.add_argument("--crop", type=int, nargs=2, default=[384, 768], metavar=("H", "W"))
    parser.add_argument("--top", type=int, default=25, help="rows of the table per backend")
    parser.add_argument("--cuda-graph", action="store_true", help="trace the capture of the graphed step instead")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    if not torch.cuda.is_available():
        parser.error("needs a CUDA device")
    args.out.mkdir(parents=True, exist_ok=True)
    results = [trace(backend, args.stride, *args.crop, graphed=args.cuda_graph) for backend in args.backends]
    env = environment()
    (args.out / "memory_peak.json").write_text(json.dumps(dict(environment=env, results=results), indent=1))
    lines = ["# memory_peak", "", ", ".join(f"{k} {v}" for k, v in env.items()), ""]
    for r in results:
        op = r["peak_op"]
        lines += [f"## {r['backend']}, stride {r['stride']}, {r['crop']}{', the CUDA-graph capture' if r['graphed'] else ''}", "",
                  f"Peak {r['peak_mb']} MB ({r['peak_extra_mb']} MB above the {r['base_mb']} MB allocated before the step), "
                  f"reached in op {op['index']} of {r['ops']}: {op['op']} ({op['phase']}, module {op['module'] or '-'}, "
                  f"autograd node {op['autograd_node'] or '-'}; phases start at ops "
                  f"{', '.join(f'{k} {v}' for k, v in r['phase_starts'].items())}); {r['allocated_after_peak_op_mb']} MB allocated right after it "
                  f"(the rest was the op's own scratch). Second step stopped at the same op: {r['same_op_in_second_step']}. "
                  f"Each phase's peak above the baseline: {', '.join(f'{k} {v} MB' for k, v in r['phase_peaks_extra_mb'].items())}.",
                  "", "Live blocks after that op, by the op that allocated them:", "",
                  markdown_table(r["live"][: args.top], ["mb", "blocks", "phase", "module", "autograd_node", "op", "tensor"]), ""]
    (args.out / "memory_peak.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
