"""Run-time recombination of dynamic light sets on the GPU (GLSL compute through moderngl).

See docs/runtime.md. ``layout`` holds the buffer layouts (numpy twins of the
std430 structs in ``runtime_glsl/layout.glsl``) and the tiling plan; ``host``
the GL host (:class:`~uberbake.runtime.host.Combiner`); shaders are built with
``glsl`` (``#version``, defines, includes, ``#line``). Importing this package
does not create a GL context.
"""
from .host import Combiner, OutputPage, UpdateReport, create_context
from .layout import BINDINGS, SET_WEIGHT_DTYPE, TILE_DTYPE, TilePlan, plan_tiles, tile_values

__all__ = ["Combiner", "OutputPage", "UpdateReport", "create_context",
           "BINDINGS", "SET_WEIGHT_DTYPE", "TILE_DTYPE", "TilePlan", "plan_tiles", "tile_values"]
