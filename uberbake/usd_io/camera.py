"""Read a UsdGeom.Camera as the preview renderer's look-at camera.

``uberbake preview --camera PRIM`` looks the camera up on the *lit
composition* of a bake ([bake layer, level], as ``read_bake.load_bake``
composes it), so a camera authored in the level, in a shot layer sublayered
into it, or in the bake's over-layer is found alike.
"""
from __future__ import annotations

import math
import os

import numpy as np

from uberbake.errors import StageOpenError, UberBakeError

__all__ = ["camera_from_prim", "read_camera", "read_bake_camera"]


def camera_from_prim(prim, time=None) -> dict:
    """Look-at camera of a ``UsdGeom.Camera`` prim at ``time`` (default: the default time).

    Returns dict(eye (3,), target (3,), up (3,), fov_deg) in world space:
    eye = the camera's origin, target = eye + its -Z axis (unit length), up = its
    +Y axis, fov_deg = 2 atan(verticalAperture / (2 focalLength)) in degrees
    (the vertical field of view; the image's aspect is the preview's width / height,
    not the horizontal aperture). Clipping planes are not used (the preview fits
    near/far to the scene bounds).

    Raises UberBakeError when the prim is not a camera or its values are degenerate.
    """
    from pxr import Gf, Usd, UsdGeom

    t = Usd.TimeCode.Default() if time is None else Usd.TimeCode(time)
    path = str(prim.GetPath()) if prim else None
    if not prim or not prim.IsA(UsdGeom.Camera):
        kind = prim.GetTypeName() if prim else "nothing"
        raise UberBakeError(f"not a UsdGeom.Camera (found {kind or 'an untyped prim'})", prim=path)
    cam = UsdGeom.Camera(prim)
    focal = float(cam.GetFocalLengthAttr().Get(t))
    vap = float(cam.GetVerticalApertureAttr().Get(t))
    if not (math.isfinite(focal) and math.isfinite(vap) and focal > 0 and vap > 0):
        raise UberBakeError(f"camera needs focalLength > 0 and verticalAperture > 0, got {focal}, {vap}",
                            prim=path)
    xf = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(t)
    eye = np.array(xf.Transform(Gf.Vec3d(0, 0, 0)), np.float64)
    fwd = np.array(xf.TransformDir(Gf.Vec3d(0, 0, -1)), np.float64)
    up = np.array(xf.TransformDir(Gf.Vec3d(0, 1, 0)), np.float64)
    nf, nu = np.linalg.norm(fwd), np.linalg.norm(up)
    if not (np.all(np.isfinite(eye)) and nf > 1e-12 and nu > 1e-12 and np.isfinite(nf + nu)):
        raise UberBakeError("camera transform is degenerate (singular or non-finite)", prim=path)
    fov = math.degrees(2.0 * math.atan(vap / (2.0 * focal)))
    return dict(eye=eye, target=eye + fwd / nf, up=up / nu, fov_deg=float(fov))


def read_camera(layers, prim_path: str, time=None) -> dict:
    """Camera ``prim_path`` of the composition of ``layers`` (a path or a list, strongest first).

    See `camera_from_prim`. Raises StageOpenError for a layer that cannot be opened,
    UberBakeError when the prim is missing or not a camera.
    """
    from pxr import Sdf, Usd

    layers = [layers] if isinstance(layers, (str, os.PathLike)) else list(layers)
    for p in layers:
        if not os.path.exists(p):
            raise StageOpenError("layer does not exist", file=str(p))
    root = Sdf.Layer.CreateAnonymous("camera.usda")
    root.subLayerPaths = [os.path.abspath(os.fspath(p)) for p in layers]
    try:
        stage = Usd.Stage.Open(root)
    except Exception as e:  # pxr raises Tf.ErrorException
        raise StageOpenError(f"cannot compose: {str(e).strip().splitlines()[-1]}", file=str(layers[0]))
    if not Sdf.Path.IsValidPathString(prim_path) or not Sdf.Path(prim_path).IsAbsolutePath():
        raise UberBakeError(f"camera {prim_path!r} is not an absolute prim path", file=str(layers[0]))
    prim = stage.GetPrimAtPath(prim_path)
    if not prim:
        from pxr import UsdGeom

        cams = [str(p.GetPath()) for p in stage.Traverse() if p.IsA(UsdGeom.Camera)]
        raise UberBakeError(f"no prim {prim_path} in the composition (cameras: {', '.join(cams) or 'none'})",
                            file=str(layers[0]))
    return camera_from_prim(prim, time)


def read_bake_camera(bake_data, prim_path: str, time=None) -> dict:
    """Camera ``prim_path`` of a bake's lit composition [bake layer, level] (a `BakeData`)."""
    return read_camera([bake_data.bake_path, bake_data.stage_path], prim_path, time)
