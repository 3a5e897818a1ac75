"""Builds the compiled loops (colmap_rig/_kernels.c, C99 + OpenMP) at install time; the rest of the
package's metadata is in pyproject.toml."""

from setuptools import Extension, setup

# the flags of colmap_rig.compiled.CFLAGS and LIBS (the source-checkout build); the library is loaded with
# ctypes, so it exports plain C functions and needs neither Python's nor numpy's headers
setup(ext_modules=[Extension("colmap_rig._kernels", sources=["colmap_rig/_kernels.c"],
                             extra_compile_args=["-O3", "-fopenmp", "-std=c99"], extra_link_args=["-fopenmp"],
                             libraries=["m"])])
