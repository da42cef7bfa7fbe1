"""Offline encoder: raw BTF → packed file (PCA over view subsets, quantization, error report)."""
from .encoder import compress, compress_file

__all__ = ["compress", "compress_file"]
