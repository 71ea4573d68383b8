"""Shared pytest setup: import uberbake first so the USD plugin is registered
before any test opens a stage (registration order matters, see USD-NOTES)."""
import os
import pathlib

import uberbake  # noqa: F401  (registers the schema plugin)

REPO = pathlib.Path(__file__).resolve().parents[1]
STAGES = REPO / "stages"
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


import pytest  # noqa: E402


@pytest.fixture(scope="module")
def ctx():
    """A headless OpenGL 4.3 context (EGL, Mesa llvmpipe here). Without one the GL tests
    are skipped on a developer machine but FAIL under CI, where the context must exist."""
    from uberbake.errors import RuntimeContextError
    from uberbake.runtime import glsl

    try:
        c = glsl.create_context()
    except RuntimeContextError as e:
        if os.environ.get("CI"):
            pytest.fail(f"CI needs an OpenGL 4.3 context: {e}")
        pytest.skip(f"no OpenGL 4.3 context: {e}")
    yield c
    c.release()


def splitmix64(seed, i):
    """Output i of SplitMix64 (Steele et al. 2014) in plain Python integers: the reference."""
    M = (1 << 64) - 1
    z = (int(seed) + (int(i) + 1) * 0x9E3779B97F4A7C15) & M
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M
    return ((z ^ (z >> 31)) >> 11) * 2.0 ** -53
