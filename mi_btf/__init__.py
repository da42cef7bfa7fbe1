"""mi-btf: PCA-compressed measured materials (BTFs) for Mitsuba 3 and the web.

Data flow: raw BTF (:mod:`mi_btf.raw`) → :mod:`compress` → packed file
(:mod:`mi_btf.packed`) → decoders (:mod:`mi_btf.decode`, the Mitsuba BSDF,
the WebGL viewer).
"""
__version__ = "0.1.0"


def register():
    """Register the ``btf`` BSDF for the current Mitsuba variant (see :mod:`mi_btf.bsdf`)."""
    from .bsdf import register as _register
    return _register()
