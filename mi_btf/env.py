"""Choosing a Mitsuba variant, with a clear word when Dr.Jit's LLVM is too old."""
from __future__ import annotations

import os

DEFAULT_VARIANTS = ("cuda_ad_rgb", "llvm_ad_rgb")
MIN_LLVM = (16, 0, 0)


class BackendError(RuntimeError):
    pass


def check_llvm() -> tuple[int, int, int]:
    """Version of the libLLVM that Dr.Jit loaded; raises :class:`BackendError`
    (one line, with the fix) when it is missing or older than 16."""
    import drjit as dr

    if not dr.has_backend(dr.JitBackend.LLVM):
        raise BackendError("Dr.Jit found no usable libLLVM: install LLVM >= 16 "
                           "(apt-get install -y libllvm19) or set DRJIT_LIBLLVM_PATH")
    ver = tuple(dr.detail.llvm_version())
    if ver < MIN_LLVM:
        where = os.environ.get("DRJIT_LIBLLVM_PATH", "the system libLLVM")
        raise BackendError(f"Dr.Jit loaded libLLVM {'.'.join(map(str, ver))} ({where}), which crashes on "
                           f"dr.minimum; it needs LLVM >= 16: apt-get install -y libllvm19 "
                           f"(or point DRJIT_LIBLLVM_PATH at libLLVM-19.so)")
    return ver


def set_variant(variant: str | None = None) -> str:
    """Set a Mitsuba variant (default: $MI_BTF_VARIANT, else cuda_ad_rgb when a
    GPU is usable, else llvm_ad_rgb) and return its name."""
    import mitsuba as mi

    variant = variant or os.environ.get("MI_BTF_VARIANT")
    if variant is None:
        import drjit as dr
        variant = "cuda_ad_rgb" if dr.has_backend(dr.JitBackend.CUDA) else "llvm_ad_rgb"
    if variant not in mi.variants():
        raise BackendError(f"Mitsuba variant {variant!r} is not available; have: {', '.join(mi.variants())}")
    if variant.startswith("llvm"):
        check_llvm()
    if mi.variant() != variant:
        mi.set_variant(variant)
    return variant
