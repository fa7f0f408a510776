"""Every Triton kernel compiles for an H100 (sm_90a) at the model's configurations, without a GPU.

Runs ``python -m bench.sm90`` in a child process (it needs Triton out of interpreter mode,
which this process is in on CPU machines): compile errors, shared memory beyond a block's
227 KB and grid axes beyond their limits fail here, long before a GPU run.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("triton.backends.nvidia.compiler")

from aau_kernels.conv3x3 import triton as conv3x3  # noqa: E402
from aau_kernels.layer_norm import triton as layer_norm  # noqa: E402
from aau_kernels.linear import triton as linear  # noqa: E402
from aau_kernels.mlp import triton as mlp  # noqa: E402
from aau_kernels.row_attention import triton as row  # noqa: E402
from aau_kernels.sinkhorn import triton as sinkhorn  # noqa: E402
from aau_kernels.window_attention import triton as window  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def test_every_kernel_compiles_for_sm90(tmp_path):
    env = dict(os.environ, TRITON_INTERPRET="0", PYTHONWARNINGS="ignore")
    done = subprocess.run([sys.executable, "-m", "bench.sm90", "--cases", "model", "--out", str(tmp_path)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    (result,) = tmp_path.glob("sm90_model_triton*.json")
    rows = json.loads(result.read_text())["rows"]
    failed = [r for r in rows if r["status"] != "ok"]
    assert done.returncode == 0 and not failed, failed or done.stderr[-3000:]
    kernels = {name for module in (window, row, sinkhorn, layer_norm, conv3x3, linear, mlp)
               for name in vars(module) if name.endswith("_kernel")}
    assert kernels <= {r["kernel"] for r in rows}, "kernels never launched by the cases"
    assert all(r["regs"] > 0 for r in rows)
    # The matmul kernels' launch settings were chosen to keep their registers: no spills at any
    # model width in bf16 (the model's inference; float32 MLP tiles spill 4 B at level 0 on 3.6).
    matmuls = ("_linear_fwd_kernel", "_mlp_fwd_kernel", "_conv3x3_fwd_kernel")
    assert [r for r in rows if r["kernel"] in matmuls and "bf16" in r["case"] and r["spill_bytes"]] == []
