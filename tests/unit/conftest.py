"""Fixtures shared by the unit tests."""

from __future__ import annotations

import pytest
from kernel_builds import NARROWER_BUILDS


@pytest.fixture(scope="session")
def kernel_build(tmp_path_factory):
    """kernel_build(name) -> the kernel as loaded here ("native") or one of NARROWER_BUILDS,
    each compiled once per session; skips the test where a build cannot be made."""
    import rndf.native as native
    from rndf.native import NativeUnavailable

    built: dict = {}

    def get(name: str):
        if name == "native":
            return native.load_library()
        if name not in built:
            try:
                built[name] = native.build_library(tmp_path_factory.mktemp(name), NARROWER_BUILDS[name][0])
            except NativeUnavailable as e:  # e.g. a compiler that does not take the flag
                built[name] = e
        if isinstance(built[name], NativeUnavailable):
            pytest.skip(f"no {name} build here: {built[name]}")
        return built[name]

    return get
