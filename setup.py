"""Only the compiled kernels; everything else is in pyproject.toml.

The extension is optional: without a C compiler the package installs and runs its Python
references of the same arithmetic (crdagger.native), at a fraction of the speed.
-ffp-contract=off and -fno-builtin keep the compiled arithmetic bit-identical to Python's
(no fused multiply-adds, no sin/cos fused into sincos, pow(x, 2) left to libm).
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "crdagger._native",
            ["src/crdagger/_native.c"],
            extra_compile_args=["-O2", "-ffp-contract=off", "-fno-builtin", "-fno-fast-math"],
            optional=True,
        )
    ]
)
