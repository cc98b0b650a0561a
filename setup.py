"""Build of the optional compiled MPSMC tick and plant period (everything else is in pyproject.toml).

``pip install -e .`` (``./dev setup``) compiles ``common/control/mpsmc/_kernel.c`` with the
system C compiler, the Python headers and numpy's headers (numpy is a build
requirement in pyproject.toml); it links no other library (LAPACK's dgesdd is taken
from scipy.linalg.cython_lapack when the module is imported). The default controller path (``kernel = "numpy"``) never imports it.
"""

import numpy
from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "teleop.common.control.mpsmc._kernel",
            sources=["common/control/mpsmc/_kernel.c"],
            include_dirs=[numpy.get_include()],
            extra_compile_args=["-O2", "-std=c99", "-fno-fast-math"],
            # a machine without a C compiler still installs; kernel = "native" then
            # fails with a ConfigError that says so (native.py), never a silent numpy run
            optional=True,
        ),
        Extension(
            # the opt-in compiled plant period (MujocoPlant(kernel="native")); MuJoCo's
            # functions are taken from the loaded libmujoco at run time: nothing linked
            "teleop.common.sim.plants._plant",
            sources=["common/sim/plants/_plant.c"],
            include_dirs=[numpy.get_include()],
            extra_compile_args=["-O2", "-std=c99", "-fno-fast-math", "-ffp-contract=off"],
            optional=True,
        ),
    ]
)
