"""Embree queries from compiled loops: the ray kernels' path to the library embreex ships.

``embreex.EmbreeScene.run`` answers a batch of rays with one ``rtcIntersect1`` per ray, but
per ray it also copies the ray into a ``RTCRayHit``, writes seven output arrays, and
``raytrace.RayTracer`` then remaps and copies them again: about 30-40 ns per ray on top of
Embree's own traversal (docs/bake-benchmark.md, "The Embree call"). This module calls the
same Embree library (the ``libembree4`` that embreex links, found among the libraries the
process has loaded) from numba loops, in packets of eight rays (``rtcIntersect8`` /
``rtcOccluded8``: the kernels' rays come in coherent runs), writing the answers straight
into the caller's arrays. It reimplements nothing of Embree or of embreex's scene set-up: the
scene is built exactly as ``embreex.mesh_construction.TriangleMesh`` builds it (one
triangle geometry, float3 vertices with a 16-byte stride, uint3 indices, the robust scene
flag embreex sets), so the BVH and every hit are the same; ``tests/test_embree.py`` checks
hit for hit against embreex.

``available()`` is False (and ``RayTracer`` uses embreex's ``run``) when the library cannot
be found, when its self-test fails (a struct layout that differs from Embree 4's), or when
``UBERBAKE_EMBREE=embreex`` is set.

Struct layout (Embree 4 ``rtcore_ray.h``, 32-byte aligned, structure of arrays): ``RTCRay8``
= org xyz, tnear, dir xyz, time, tfar (float32[8] each), mask, id, flags (uint32[8]): words
0-95; ``RTCHit8`` = Ng xyz, u, v (float32[8]), primID, geomID, instID[1] (uint32[8]): words
96-159. The valid mask is int32[8], -1 for a live lane.
"""
from __future__ import annotations

import ctypes
import os
import threading

import numpy as np
from numba import types

from uberbake.jit import kernel

__all__ = ["available", "Scene", "intersect_rays", "occluded_rays", "INVALID"]

INVALID = np.uint32(0xFFFFFFFF)
_FLOAT3, _UINT3 = 0x9003, 0x5003            # RTCFormat
_BUFFER_INDEX, _BUFFER_VERTEX = 0, 1        # RTCBufferType
_GEOMETRY_TRIANGLE = 0                      # RTCGeometryType
_SCENE_FLAG_ROBUST = 1 << 2                 # RTCSceneFlags (embreex's default, robust=True)


_state: dict = {}
_lock = threading.Lock()


def _library_path() -> str | None:
    """The libembree4 that embreex's extension loaded (so both use one library), else the
    system's."""
    try:
        import embreex.rtcore_scene  # noqa: F401  (loads the library it links)
    except ImportError:
        return None
    try:
        with open("/proc/self/maps") as f:
            for line in f:
                p = line.split()[-1] if line.strip() else ""
                if os.path.basename(p).startswith("libembree4") and os.path.exists(p):
                    return p
    except OSError:
        pass
    import ctypes.util

    return ctypes.util.find_library("embree4")


def _setup(path: str):
    vp, sz, u32, i32 = ctypes.c_void_p, ctypes.c_size_t, ctypes.c_uint, ctypes.c_int
    lib = ctypes.CDLL(path)
    sig = {
        "rtcNewDevice": (vp, [ctypes.c_char_p]),
        "rtcReleaseDevice": (None, [vp]),
        "rtcGetDeviceError": (i32, [vp]),
        "rtcNewScene": (vp, [vp]),
        "rtcSetSceneFlags": (None, [vp, i32]),
        "rtcCommitScene": (None, [vp]),
        "rtcReleaseScene": (None, [vp]),
        "rtcNewGeometry": (vp, [vp, i32]),
        "rtcSetNewGeometryBuffer": (vp, [vp, i32, u32, i32, sz, sz]),
        "rtcCommitGeometry": (None, [vp]),
        "rtcAttachGeometry": (u32, [vp, vp]),
        "rtcReleaseGeometry": (None, [vp]),
    }
    for name, (res, args) in sig.items():
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, args
    import llvmlite.binding as llvm

    llvm.load_library_permanently(path)      # the kernels call rtcIntersect8/rtcOccluded8 by name
    return lib


def _self_test() -> bool:
    """One triangle, two rays: the hit fields land where this module reads them."""
    tri = np.array([[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]]], np.float32)
    sc = Scene(tri)
    o = np.array([[0.25, 0.5, 0.0], [2.0, 2.0, 0.0]], np.float32)
    d = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], np.float32)
    far = np.full(2, 10.0, np.float32)
    gid = np.arange(1, dtype=np.int64)
    t_ = np.empty(2, np.int64)
    u, v, t = (np.empty(2, np.float32) for _ in range(3))
    ng = np.empty((2, 3), np.float32)
    intersect_rays(sc.handle, o, d, far, 1, gid, t_, u, v, t, ng)
    occ = np.empty(2, np.bool_)
    occluded_rays(sc.handle, o, d, far, 1, occ)
    return (t_.tolist() == [0, -1] and abs(u[0] - 0.25) < 1e-6 and abs(v[0] - 0.5) < 1e-6
            and abs(t[0] - 1.0) < 1e-6 and t[1] == np.inf and abs(ng[0, 2] - 1.0) < 1e-6
            and occ.tolist() == [True, False])


def available() -> bool:
    """Whether the compiled Embree path can be used (decided once per process)."""
    with _lock:
        if "ok" in _state:
            return _state["ok"]
        _state["ok"] = False
        if os.environ.get("UBERBAKE_EMBREE", "").strip().lower() == "embreex":
            return False
        path = _library_path()
        if not path:
            return False
        try:
            _state["lib"] = _setup(path)
            _state["device"] = _state["lib"].rtcNewDevice(None)
            if not _state["device"]:
                return False
        except (OSError, AttributeError):
            return False
        try:                           # under the lock: no caller sees True before the test
            ok = _self_test()
        except Exception:              # pragma: no cover - a library this module does not know
            ok = False
        _state["ok"] = ok
        return ok


class Scene:
    """An Embree scene of one triangle soup, built as embreex's ``TriangleMesh`` builds it.

    tris : (T, 3, 3) float32 world corners. ``handle`` (int) is what the kernels take.
    The scene is released with the object.
    """

    def __init__(self, tris: np.ndarray):
        lib, dev = _state["lib"], _state["device"]
        tris = np.asarray(tris, np.float32).reshape(-1, 3, 3)
        nt = int(tris.shape[0])
        self._release, self._vp = lib.rtcReleaseScene, ctypes.c_void_p
        self.handle = 0
        scene = lib.rtcNewScene(dev)
        if not scene:
            raise RuntimeError(f"rtcNewScene failed (Embree error {lib.rtcGetDeviceError(dev)})")
        self.handle = int(scene)
        lib.rtcSetSceneFlags(scene, _SCENE_FLAG_ROBUST)
        if nt:
            geom = lib.rtcNewGeometry(dev, _GEOMETRY_TRIANGLE)
            vb = lib.rtcSetNewGeometryBuffer(geom, _BUFFER_VERTEX, 0, _FLOAT3, 16, 3 * nt)
            ib = lib.rtcSetNewGeometryBuffer(geom, _BUFFER_INDEX, 0, _UINT3, 12, nt)
            if not (geom and vb and ib):
                raise MemoryError(f"Embree could not allocate a scene of {nt:,} triangles "
                                  f"(error {lib.rtcGetDeviceError(dev)})")
            V = np.ctypeslib.as_array(ctypes.cast(vb, ctypes.POINTER(ctypes.c_float)), (3 * nt, 4))
            V[:, :3] = tris.reshape(-1, 3)
            V[:, 3] = 0.0
            ix = np.ctypeslib.as_array(ctypes.cast(ib, ctypes.POINTER(ctypes.c_uint32)), (3 * nt,))
            ix[:] = np.arange(3 * nt, dtype=np.uint32)
            lib.rtcCommitGeometry(geom)
            lib.rtcAttachGeometry(scene, geom)
            lib.rtcReleaseGeometry(geom)
        lib.rtcCommitScene(scene)                       # the BVH build
        err = lib.rtcGetDeviceError(dev)
        if err:
            raise RuntimeError(f"Embree scene build failed (error {err})")

    def __del__(self):
        if self.handle:
            self._release(self._vp(self.handle))   # bound here: module globals may be gone at exit
            self.handle = 0


# Rays go to Embree in packets of PACKET (``rtcIntersect8`` / ``rtcOccluded8``). The kernels'
# rays come in runs that share an origin and point at one light or one hemisphere (a
# receiver's samples, ``direct_kernels`` / ``gather_kernels``), and a packet traverses the
# BVH once for all its rays: on level.usda's draft rays, 82 -> 32 ns per shadow ray and
# 108 -> 83 ns per gather ray against ``rtcIntersect1`` one by one, with the same answers
# (docs/bake-benchmark.md, "Fifth session"). 8 is AVX2's native width; AVX-512's 16 measured no
# faster for occlusion and slower for closest hits. Embree answers a packet as it answers
# its rays one at a time (tests/test_embree.py checks against embreex's single rays).
PACKET = 8
_RAY_WORDS = 12 * PACKET            # RTCRay8: 12 SoA fields (org xyz, tnear, dir xyz, time, tfar, mask, id, flags)
_RAYHIT_WORDS = 20 * PACKET         # RTCRayHit8: + RTCHit8 (Ng xyz, u, v, primID, geomID, instID[1])
_valid_sig = types.void(types.uintp, types.uintp, types.uintp, types.uintp)
_intersect8 = types.ExternalFunction("rtcIntersect8", _valid_sig)
_occluded8 = types.ExternalFunction("rtcOccluded8", _valid_sig)


@kernel(inline="always")
def _aligned(buf, n):
    """A 64-byte aligned (n,) view of buf (at least n + 16 words) and its address."""
    o = ((64 - buf.ctypes.data % 64) % 64) // 4
    a = buf[o:o + n]
    return a, a.ctypes.data


@kernel(inline="always")
def _load_packet(R, Ri, V, org, dirs, tfar, tstep, s, c):
    """Rays s..s+c-1 into the SoA packet R (float32 words) / Ri (their uint32 view); lanes
    past c are switched off in the valid mask V (-1 on, 0 off)."""
    W = PACKET
    for j in range(W):
        if j < c:
            r = s + j
            R[j], R[W + j], R[2 * W + j] = org[r, 0], org[r, 1], org[r, 2]
            R[4 * W + j], R[5 * W + j], R[6 * W + j] = dirs[r, 0], dirs[r, 1], dirs[r, 2]
            R[3 * W + j], R[7 * W + j] = np.float32(0.0), np.float32(0.0)        # tnear, time
            R[8 * W + j] = tfar[r * tstep]
            Ri[9 * W + j], Ri[10 * W + j], Ri[11 * W + j] = INVALID, np.uint32(0), np.uint32(0)
            V[j] = -1
        else:
            V[j] = 0


@kernel
def intersect_rays(scene, org, dirs, tfar, tstep, gid, tri, u, v, t, ng):
    """Closest hits of rays ``org + t dirs``, t in [0, tfar] (``rtcIntersect8`` per PACKET
    consecutive rays).

    scene : ``Scene.handle``; org, dirs (m, 3) float32; tfar (m,) float32 read at
    ``r * tstep`` (tstep 0: one value for every ray); gid (T,) int64 global id of Embree
    primitive p, or (0,) when they are the same (a random gather into a large ``gid`` costs a
    cache miss per ray). Outputs (m,): tri int64 (-1 on a miss), u, v, t float32 (0, 0, inf on a
    miss), ng (m, 3) float32 unnormalised geometric normal (0 on a miss).
    """
    W = PACKET
    R, addr = _aligned(np.empty(_RAYHIT_WORDS + 16, np.float32), _RAYHIT_WORDS)
    Ri = R.view(np.uint32)
    V, vaddr = _aligned(np.empty(W + 16, np.int32), W)
    ident = 1 if gid.shape[0] == 0 else 0          # no mapping: Embree's id is the global one
    m = org.shape[0]
    for s in range(0, m, W):
        c = min(W, m - s)
        _load_packet(R, Ri, V, org, dirs, tfar, tstep, s, c)
        for j in range(W):
            Ri[17 * W + j], Ri[18 * W + j], Ri[19 * W + j] = INVALID, INVALID, INVALID
        _intersect8(vaddr, scene, addr, 0)
        for j in range(c):
            r = s + j
            p = Ri[17 * W + j]
            if p != INVALID:
                tri[r] = gid[p] if ident == 0 else np.int64(p)
                u[r], v[r], t[r] = R[15 * W + j], R[16 * W + j], R[8 * W + j]
                ng[r, 0], ng[r, 1], ng[r, 2] = R[12 * W + j], R[13 * W + j], R[14 * W + j]
            else:
                tri[r] = -1
                u[r], v[r], t[r] = np.float32(0.0), np.float32(0.0), np.float32(np.inf)
                ng[r, 0], ng[r, 1], ng[r, 2] = np.float32(0.0), np.float32(0.0), np.float32(0.0)


@kernel
def occluded_rays(scene, org, dirs, tfar, tstep, out):
    """out[r] (bool) = something blocks ``org + t dirs`` for t in [0, tfar] (``rtcOccluded8``
    per PACKET consecutive rays; Embree sets an occluded ray's tfar to -inf); arguments as
    ``intersect_rays``."""
    W = PACKET
    R, addr = _aligned(np.empty(_RAY_WORDS + 16, np.float32), _RAY_WORDS)
    Ri = R.view(np.uint32)
    V, vaddr = _aligned(np.empty(W + 16, np.int32), W)
    m = org.shape[0]
    for s in range(0, m, W):
        c = min(W, m - s)
        _load_packet(R, Ri, V, org, dirs, tfar, tstep, s, c)
        _occluded8(vaddr, scene, addr, 0)
        for j in range(c):
            out[s + j] = R[8 * W + j] < np.float32(0.0)
