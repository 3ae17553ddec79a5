"""The compiled navigation core (fusion/_navcore.c): everything else is in pyproject.toml.

``optional=True``: where no C compiler or no Python headers are found the install goes on
without it and the filters run the Python reference (``fusion.navcore``; the daemon says
so once at start-up). ``-ffp-contract=off``: no fused multiply-add (GCC contracts by
default on targets that have FMA, e.g. the Raspberry Pi's aarch64), so the scalar kernels
round as CPython's float arithmetic does; ``-fno-builtin-pow`` (and sin, cos, atan2): the
libm calls that CPython's ``x ** 2``, ``math.sin`` ... make, not GCC's inline ``x * x`` or
a merged ``sincos`` (``pow(x, 2)`` and ``x * x`` differ in the last bit now and then)
(tests/test_navcore.py).
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "fusion._navcore",
            sources=["fusion/_navcore.c"],
            extra_compile_args=["-O2", "-std=c99", "-ffp-contract=off", "-fno-builtin-pow",
                                "-fno-builtin-sin", "-fno-builtin-cos", "-fno-builtin-atan2"],
            optional=True,
        )
    ]
)
