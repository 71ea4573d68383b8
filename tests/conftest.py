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
