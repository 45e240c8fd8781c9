"""The compiled part of the package; everything else is in pyproject.toml.

`hil.harness._fastref`, the reference run's loop in C (src/hil/harness/_fastref.c with
the C ECU's law, src/ecu/c/law.c), is optional: where it does not build, `pip install`
still succeeds and `hil reference` runs its pure-Python loop, which gives the same trace.
-ffp-contract=off keeps a*b + c two roundings, as in Python (docs/performance.md).
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension(
    "hil.harness._fastref",
    sources=["src/hil/harness/_fastref.c", "src/ecu/c/law.c"],
    include_dirs=["src/ecu/c"],
    depends=["src/ecu/c/law.h"],
    extra_compile_args=["-std=c11", "-O2", "-ffp-contract=off", "-fno-fast-math"],
    optional=True,
)])
