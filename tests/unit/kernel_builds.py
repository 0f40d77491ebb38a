"""The C kernel's builds for narrower vector units, used by the conftest fixture
``kernel_build`` and the tests that parametrize over them."""

# Builds of the C kernel for CPUs without AVX-512 (x86 flags; elsewhere they skip), with the
# vector width each gives: AVX2 with FMA, and SSE (4 floats, as on Arm's NEON; products and
# sums unfused). Both take GELU by the erf formulas instead of the tables.
NARROWER_BUILDS = {"avx2": (("-mno-avx512f",), 8), "sse": (("-mno-avx",), 4)}
