"""The xatlas worker process: unwraps meshes sent to it on stdin, answers on stdout.

``uberbake.bake.unwrap`` starts it as ``python -c`` code that loads this file by path, so the
worker imports only numpy and xatlas: not ``uberbake`` (no USD plugin registration) and, unlike
a ``multiprocessing`` spawn worker, not the caller's ``__main__`` script either (a pipeline
script without an ``if __name__ == "__main__":`` guard would run again in the worker).

Messages both ways are an 8-byte little-endian length, then a pickle:
request ``(points (v, 3) float32, triangles (t, 3) uint32, texels_per_unit, padding)``;
answer ``("ok", (uv (t, 3, 2) float32, width, height))`` or ``("error", message)``.
The worker exits at the end of its input.
"""
from __future__ import annotations

import os
import pickle
import struct
import sys

import numpy as np


def unwrap(points: np.ndarray, triangles: np.ndarray, texels_per_unit: float,
           padding: int) -> tuple[np.ndarray, int, int]:
    """Run xatlas on one mesh.

    points : (v, 3) float32; triangles : (t, 3) uint32; texels_per_unit in object units.
    Returns (uv (t, 3, 2) float32 normalised xatlas UVs, x right / y down, width, height).
    Raises RuntimeError when xatlas produces nothing usable.
    """
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(points, triangles)
    pack = xatlas.PackOptions()
    pack.texels_per_unit = float(texels_per_unit)
    pack.padding = int(padding)
    pack.bilinear = True
    pack.resolution = 0
    atlas.generate(xatlas.ChartOptions(), pack)
    if atlas.atlas_count != 1 or atlas.width <= 0 or atlas.height <= 0:
        raise RuntimeError(f"xatlas produced {atlas.atlas_count} atlases of {atlas.width}x{atlas.height}")
    vmapping, indices, uvs = atlas[0]
    indices = np.asarray(indices, np.int64)
    if indices.shape != triangles.shape:
        raise RuntimeError(f"xatlas returned {indices.shape[0]} faces for {triangles.shape[0]}")
    if not np.array_equal(np.asarray(vmapping)[indices], triangles.astype(np.int64)):
        raise RuntimeError("xatlas reordered the faces")
    uv = np.asarray(uvs, np.float32)[indices]
    if not np.isfinite(uv).all():
        raise RuntimeError("xatlas returned non-finite UVs")
    return uv, int(atlas.width), int(atlas.height)


def _read_exact(f, n: int) -> bytes | None:
    buf = bytearray()
    while len(buf) < n:
        chunk = f.read(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return bytes(buf)


def write_message(f, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    f.write(struct.pack("<Q", len(data)))
    f.write(data)
    f.flush()


def serve() -> None:
    """Answer requests on stdin until it ends. Answers go to the original stdout; anything else
    written to file descriptor 1 (a library's own printing) goes to stderr instead, so it cannot
    corrupt a message."""
    inp = sys.stdin.buffer
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    while True:
        head = _read_exact(inp, 8)
        if head is None:
            return
        body = _read_exact(inp, struct.unpack("<Q", head)[0])
        if body is None:
            return
        try:
            answer = ("ok", unwrap(*pickle.loads(body)))
        except (RuntimeError, ValueError) as e:      # xatlas's own verdict on the mesh
            answer = ("error", str(e))
        write_message(out, answer)
