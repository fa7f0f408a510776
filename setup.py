"""Installs the aau_kernels and aauformer packages, and builds the CPU extension aau_kernels._C.

``pip install --no-build-isolation -e .`` or ``python setup.py build_ext --inplace`` compile
``csrc/*.cpp`` against the installed torch (CPU code only, no CUDA needed). ``AAU_NO_EXT=1``
skips the extension; the package then runs on the pure-PyTorch reference.

The kernels are compiled with ``-O3`` and OpenMP (``at::parallel_for`` runs its threads through
OpenMP pragmas compiled into the extension; without ``-fopenmp`` it would run serially) and, by
default, ``-march=native``: the extension is built on the machine that runs it. Set
``AAU_EXT_ARCH`` to another ``-march`` value, or to an empty string for the compiler's default
target, to build for other machines.
"""
import glob
import os
import shutil
import subprocess

from setuptools import find_packages, setup


def _compiler_accepts(flag: str) -> bool:
    cxx = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
    if cxx is None:
        return False
    probe = subprocess.run([cxx, flag, "-x", "c++", "-fsyntax-only", "-"], input=b"int main() { return 0; }",
                           capture_output=True)
    return probe.returncode == 0


def extension_options() -> dict:
    if os.environ.get("AAU_NO_EXT") == "1":
        return {}
    try:
        from torch.utils.cpp_extension import BuildExtension, CppExtension
    except ImportError:  # e.g. pip's build isolation without --no-build-isolation
        print("setup.py: torch is not importable here, building without the C++ extension aau_kernels._C")
        return {}

    compile_args = ["-O3"]
    link_args = []
    if _compiler_accepts("-fopenmp"):
        compile_args.append("-fopenmp")
        link_args.append("-fopenmp")
    arch = os.environ.get("AAU_EXT_ARCH", "native")
    if arch and _compiler_accepts(f"-march={arch}"):
        compile_args.append(f"-march={arch}")
    extension = CppExtension(
        "aau_kernels._C",
        sources=sorted(glob.glob("csrc/*.cpp")),
        extra_compile_args=compile_args,
        extra_link_args=link_args,
    )
    return {"ext_modules": [extension], "cmdclass": {"build_ext": BuildExtension}}


setup(
    name="aauformer",
    version="0.1.0",
    description="AAUformer stereo matching on fused window-attention, row-attention and Sinkhorn kernels",
    packages=find_packages(include=["aau_kernels", "aau_kernels.*", "aauformer", "aauformer.*"]),
    python_requires=">=3.10",
    install_requires=["torch>=2.4", "numpy", "opencv-python-headless", "safetensors", "tqdm"],
    extras_require={"demo": ["scikit-image", "matplotlib"], "triton": ["triton>=3.3"]},
    entry_points={"console_scripts": ["aauformer=aauformer.cli:main"]},
    **extension_options(),
)
