"""Build of the optional compiled MPSMC tick (everything else is in pyproject.toml).

``pip install -e .`` (``./dev setup``) compiles ``common/control/mpsmc/_kernel.c`` with the
system C compiler and the Python headers; it needs no other library at build or link
time (LAPACK's dgesdd is taken from scipy.linalg.cython_lapack when the module is
imported). The default controller path (``kernel = "numpy"``) never imports it.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "teleop.common.control.mpsmc._kernel",
            sources=["common/control/mpsmc/_kernel.c"],
            extra_compile_args=["-O2", "-std=c99", "-fno-fast-math"],
        )
    ]
)
