"""Installs the aau_kernels and aauformer packages."""
from setuptools import find_packages, setup

setup(
    name="aauformer",
    version="0.1.0",
    description="AAUformer stereo matching on fused window-attention, row-attention and Sinkhorn kernels",
    packages=find_packages(include=["aau_kernels", "aau_kernels.*", "aauformer", "aauformer.*"]),
    python_requires=">=3.10",
    install_requires=["torch>=2.4", "numpy", "opencv-python-headless", "safetensors", "tqdm"],
    extras_require={"demo": ["scikit-image", "matplotlib"], "triton": ["triton>=3.3"]},
    entry_points={"console_scripts": ["aauformer=aauformer.cli:main"]},
)
