"""bench/model.py's bookkeeping (the timings themselves run only on a GPU)."""
import argparse
import json
import re
from pathlib import Path
from types import SimpleNamespace

import bench.model as bm


def options(**changes):
    base = dict(compile=True, inference=True, train=True, backends=["torch", "triton"], strides=[1, 2, 3, 4],
                compile_strides=[2, 3], precisions=["fp32", "bf16"], train_strides=[3, 2, 1],
                compile_workers=4, compile_budget_s=400, profile_compiled=False)
    return argparse.Namespace(**{**base, **changes})


def test_the_build_covers_exactly_the_compiled_variants_the_timed_run_makes():
    jobs = bm.compile_jobs(options())
    inference = sorted((j["backend"], j["stride"], j["precision"]) for j in jobs if j["kind"] == "inference")
    assert inference == sorted((b, s, p) for b in ("torch", "triton") for s in (2, 3) for p in ("fp32", "bf16"))
    assert sorted(j["backend"] for j in jobs if j["kind"] == "train") == ["torch", "triton"]
    assert [j["kind"] for j in bm.compile_jobs(options(train_strides=[2]))].count("train") == 0
    assert bm.compile_jobs(options(train=False, inference=False)) == []
    assert bm.compile_jobs(options(compile=False)) == []


def test_the_children_get_one_job_each_within_the_budget(monkeypatch):
    batches = []
    monkeypatch.setattr(bm, "build_in_parallel", lambda commands, workers, budget_s, what:
                        batches.append((commands, workers, budget_s)) or [0] * len(commands))
    bm.warm_compiled(options(backends=["triton"], strides=[2], precisions=["bf16"], compile_workers=2))
    (commands, workers, budget_s), = batches
    assert (workers, budget_s) == (2, 400)
    assert [json.loads(c[c.index("--warm") + 1]) for c in commands] == [
        dict(kind="inference", backend="triton", stride=2, precision="bf16"), dict(kind="train", backend="triton")]
    batches.clear()
    bm.warm_compiled(options(compile_workers=0))
    assert batches == []


def test_the_profiled_compiled_variants_are_built_once():
    jobs = bm.compile_jobs(options(profile_compiled=True, compile_strides=[3], train=False))
    profiled = [(j["backend"], j["stride"], j["precision"]) for j in jobs if j["stride"] == 2]
    assert profiled == [("torch", 2, "bf16"), ("triton", 2, "bf16")]
    assert len(bm.compile_jobs(options(profile_compiled=True, train=False))) == len(bm.compile_jobs(options(train=False)))


def test_kernel_categories():
    names = {
        "_window_attention_fwd_kernel": "window attention", "_window_attention_bwd_kernel": "window attention",
        "_table_grad_kernel": "window attention", "_sinkhorn_bwd_scores_kernel": "sinkhorn",
        "_layer_norm_bwd_kernel": "layer norm", "_attention_fwd_kernel": "row attention", "_bwd_kernel": "row attention",
        "_logits_fwd_kernel": "row attention", "_band_table_grad_kernel": "row attention", "_mlp_fwd_kernel": "mlp",
        "sm90_xmma_fprop_implicit_gemm_bf16bf16_bf16f32_f32_nhwckrsc_nhwc": "convolution",
        "cutlass__5x_cudnn::Kernel<cutlass_tensorop_bf16_s16816fprop_optimized_bf16_64x64_32x10_nhwc_align8>": "convolution",
        "nvjet_sm90_tst_144x128_64x6_1x2_h_bz_coopA_bias_TNN": "matmul", "triton_poi_fused_add_gelu_3": "Inductor's fused kernels",
        "vectorized_elementwise_kernel<8, at::native::CUDAFunctor_add<c10::BFloat16>>": "other",
    }
    assert {name: bm.kernel_category(name) for name in names} == names


def test_profiles_count_kernels_not_the_annotations_around_them():
    def event(device, us, annotation=False):
        return SimpleNamespace(device_type=SimpleNamespace(name=device), self_device_time_total=us,
                               is_user_annotation=annotation)

    assert bm.is_kernel(event("CUDA", 12.0))
    # Inductor's "## Call CompiledFxGraph ... ##" range on the GPU timeline: 70 % of a compiled
    # profile's total when it was counted as a kernel (tenth run).
    assert not bm.is_kernel(event("CUDA", 28000.0, annotation=True))
    assert not bm.is_kernel(event("CPU", 12.0))
    assert not bm.is_kernel(event("CUDA", 0.0))


def test_every_kernel_of_ours_has_a_category():
    sources = (Path(bm.__file__).parents[1] / "aau_kernels").rglob("*.py")
    kernels = {name for path in sources for name in re.findall(r"@triton\.jit(?:\(.*\))?\ndef (\w+_kernel)\(", path.read_text())}
    assert len(kernels) >= 14
    ours = {name for names in bm.OUR_KERNELS.values() for name in names}
    assert kernels - ours == set()  # by exact name: "_conv3x3_fwd_kernel" would match cuDNN's "conv" pattern
