"""GLSL sources of the UberBake runtime, shipped as package data and loaded by name."""
from __future__ import annotations

from importlib.resources import files


def load(name: str) -> str:
    """Return the text of ``runtime_glsl/<name>`` (e.g. ``load("combine.comp.glsl")``)."""
    return (files(__name__) / name).read_text(encoding="utf-8")
