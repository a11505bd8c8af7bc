"""Build of the optional C kernel ``mp._cpairs`` (everything else is configured in pyproject.toml).

The kernel only speeds up ``TrajectoryDistribution.marginal`` on the CPU; without a C
compiler the build skips it (``optional=True``) and erl falls back to PyTorch.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "mp._cpairs",
            ["mp/_cpairs.c"],
            # gnu11: aligned_alloc, and GCC's default fp-contract=fast (FMA) of GNU modes;
            # no errno from sqrt (its inputs are checked positive), so it vectorises;
            # -fopenmp-simd: the reduction pragmas only, no OpenMP runtime
            extra_compile_args=["-O3", "-std=gnu11", "-fno-math-errno", "-fopenmp-simd"],
            optional=True,
        )
    ]
)
