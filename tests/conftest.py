"""Shared pytest setup: import uberbake first so the USD plugin is registered
before any test opens a stage (registration order matters, see USD-NOTES)."""
import os
import pathlib

import uberbake  # noqa: F401  (registers the schema plugin)

REPO = pathlib.Path(__file__).resolve().parents[1]
STAGES = REPO / "stages"
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
