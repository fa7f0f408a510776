"""bench/report.py turns result files into BENCHMARKS.md: targets judged from the rows, sections present."""
import json

from bench import report

ENV = {"card": "Test Card", "torch": "x", "triton": "y", "cuda": "z", "date": "today"}


def write(path, name, rows):
    (path / f"{name}.json").write_text(json.dumps({"environment": ENV, "rows": rows}))


def inference_row(stride, backend, compiled, precision, ms, peak_mb, **extra):
    return dict(stride=stride, backend=backend, compiled=compiled, precision=precision, ms=ms, peak_mb=peak_mb, **extra)


def target_verdicts(text):
    section = text.split("## Targets")[1].split("## ")[0]
    return {cells[0]: (cells[1], cells[3]) for line in section.splitlines()[4:] if line.startswith("|")
            for cells in [[c.strip() for c in line.strip("|").split("|")]]}


def test_report_judges_targets_and_links_plots(tmp_path):
    write(tmp_path, "model_inference", [
        inference_row(2, "triton", False, "bf16", 5.0, 950.0, graphed=True),  # listed first: must not pass for eager
        inference_row(2, "torch", False, "bf16", 100.0, 4000.0),
        inference_row(2, "torch", True, "bf16", 16.0, 3100.0, graphed=True),  # before the ungraphed one
        inference_row(2, "torch", True, "bf16", 20.0, 3000.0),
        inference_row(2, "triton", False, "bf16", 10.0, 900.0),
        inference_row(2, "triton", True, "bf16", 4.0, 800.0, graphed=True),
        inference_row(1, "triton", False, "bf16", 40.0, 9000.0),
        {"stride": 1, "backend": "torch", "compiled": False, "precision": "bf16", "error": "OutOfMemoryError: x"},
    ])
    write(tmp_path, "model_training", [
        dict(stride=3, crop="384x768", backend="triton", cudnn_benchmark=True, ms=1.0, peak_mb=1.0),  # not the default
        dict(stride=3, crop="384x768", backend="triton", compiled=True, ms=25.0, peak_mb=1500.0,  # nor this
             gradients_in_peak=True),
        dict(stride=3, crop="384x768", backend="torch", ms=50.0, peak_mb=6000.0, gradients_in_peak=True),
        dict(stride=3, crop="384x768", backend="triton", ms=10.0, peak_mb=1000.0, gradients_in_peak=True),
        dict(stride=3, crop="384x768", backend="triton", graphed=True, ms=2.0, peak_mb=1100.0, gradients_in_peak=True),
    ])
    (tmp_path / "model_info.json").write_text(json.dumps({"parameters": 10_830_000, "gflops": {"2": 123.0}}))
    (tmp_path / "cpu.md").write_text("# cpu\n\nenv line\n\n| op | ms |\n|---|---|\n| sinkhorn | 1 |\n")
    output = tmp_path / "docs" / "BENCHMARKS.md"
    output.parent.mkdir()
    report.main(["--results", str(tmp_path), "--output", str(output), "--note", "Partial run."])
    text = output.read_text()
    assert "\n\nPartial run.\n\n" in text
    verdicts = target_verdicts(text)
    assert verdicts["s2 bf16 speed-up vs reference eager"] == ("10.00×", "yes")
    assert verdicts["s2 bf16 speed-up vs reference eager, fused in a CUDA graph"] == ("20.00×", "yes")
    assert verdicts["s2 bf16 speed-up vs reference + compile"] == ("2.00×", "NO")
    assert verdicts["s2 bf16 speed-up vs reference + compile, fused in a CUDA graph"] == ("4.00×", "yes")
    assert verdicts["s2 bf16 speed-up vs reference eager, fused + compile in a CUDA graph"] == ("25.00×", "yes")
    assert verdicts["s2 bf16 speed-up vs reference + compile, fused + compile in a CUDA graph"] == ("5.00×", "yes")
    assert verdicts["s2 bf16 speed-up vs reference + compile in a CUDA graph, fused + compile in a CUDA graph"] == (
        "4.00×", "yes")
    assert verdicts["s2 bf16 peak memory, reference eager / fused"] == ("4.44×", "yes")
    assert verdicts["s1 bf16 peak memory, fused"] == ("8.79 GB", "NO")
    assert verdicts["s1 fp32 peak memory, fused"] == ("", "not measured")
    assert verdicts["training step s3 speed-up vs reference eager"] == ("5.00×", "yes")
    assert verdicts["training step s3 peak memory, reference / fused"] == ("6.00×", "yes")
    assert verdicts["training step s3 speed-up vs reference eager, fused in a CUDA graph"] == ("25.00×", "yes")
    assert verdicts["training step s3 peak memory, reference eager / fused in a CUDA graph"] == ("5.45×", "yes")
    assert verdicts["training step s3 speed-up vs reference eager, fused + compile"] == ("2.00×", "NO")
    assert verdicts["training step s3 peak memory, reference eager / fused + compile"] == ("4.00×", "yes")
    assert "triton + CUDA graph" in text and "triton + compile + CUDA graph" in text
    assert "Test Card" in text and "10.83 M parameters" in text and "OutOfMemoryError" in text
    assert "## CPU: the cpp backend against the reference" in text and "| sinkhorn | 1 |" in text
    assert "(../model_latency.png)" in text and (tmp_path / "model_latency.png").stat().st_size > 0


def test_training_memory_rows_without_their_gradients_say_so():
    training = [dict(stride=3, crop="384x768", backend="torch", ms=50.0, peak_mb=6000.0),
                dict(stride=3, crop="384x768", backend="triton", ms=10.0, peak_mb=1000.0)]
    targets = {r["target"]: r["measured"] for r in report.target_rows([], training)}
    assert targets["training step s3 peak memory, reference / fused (gradients not counted)"] == "6.00×"
    # a variant not measured has no ratio, hence nothing to say about its gradients
    assert targets["training step s3 peak memory, reference eager / fused in a CUDA graph"] == ""


def test_category_profiles_side_by_side(tmp_path):
    write(tmp_path, "model_profile_categories_s2", [
        {"category": "(all kernels)", "calls": 9, "ms": 15.0}, {"category": "sinkhorn", "calls": 1, "ms": 1.9}])
    write(tmp_path, "model_profile_categories_compiled_torch_s2", [
        {"category": "(all kernels)", "calls": 5, "ms": 30.0}, {"category": "convolution", "calls": 4, "ms": 3.0}])
    lines = report.category_section(tmp_path)
    table = [line for line in "\n".join(lines).splitlines() if line.startswith("|")]
    assert table[0].replace(" ", "") == "|category|fused|reference+compile|"
    assert [row.replace(" ", "") for row in table[2:]] == ["|(allkernels)|15|30|", "|sinkhorn|1.9||", "|convolution||3|"]
    (tmp_path / "empty").mkdir()
    assert report.category_section(tmp_path / "empty") == []
