"""EXR image I/O for baked lightmaps (OpenEXR's own Python bindings).

* One single-part scanline EXR per image, ZIP compressed (lossless), with
  named channels (``"A.R"``, ``"En.G"``, ``"D.X"``, ``"SH3.B"`` ...; layouts
  in docs/encoding.md and `uberbake.encode.ahd.AHD_CHANNELS`,
  `uberbake.encode.sh.sh_channel_names`).
* **Half-range policy.** ``half=True`` (the default) writes 16-bit half
  floats *only if that loses nothing that matters*: no value may exceed
  half's largest finite value (65504), and the total absolute change of
  each channel under the half round trip must stay within ``half_tolerance``
  (default 1e-3) of that channel's total absolute value (half's own rounding is
  at most 2^-11 = 4.9e-4 relative per value, so ordinary images always
  pass). Otherwise the whole image is written as 32-bit float: energy is
  never clipped or flushed silently, and every EXR reader sees true values
  (no scale factor to know about). The returned info says which and why.
* Non-finite input raises ValueError naming the image and channel; nothing
  is written.
* Writes are atomic: a temporary file in the destination folder, then
  ``os.replace``. A failure leaves no file (and an older file in place).
"""
from __future__ import annotations

import os
import uuid

import numpy as np

from .errors import OutputError

__all__ = ["HALF_MAX", "HALF_MIN_NORMAL", "write_exr", "read_exr", "choose_pixel_type"]

HALF_MAX = 65504.0
HALF_MIN_NORMAL = 2.0 ** -14          # 6.1e-5; below it half is subnormal

#: Header attributes OpenEXR defines itself; `read_exr` leaves them out of
#: the metadata it returns.
_STRUCTURAL = frozenset({
    "channels", "compression", "dataWindow", "displayWindow", "lineOrder",
    "pixelAspectRatio", "screenWindowCenter", "screenWindowWidth", "type",
    "version", "chunkCount", "tiles", "name", "view", "multiView",
})


def _exr():
    import OpenEXR  # noqa: PLC0415  (optional dependency, imported when used)

    return OpenEXR


def choose_pixel_type(arrays, half_tolerance: float = 1e-3) -> tuple[str, str, float]:
    """Decide half or float for a set of finite channel arrays.

    Parameters
    ----------
    arrays : iterable of (H, W) float arrays
    half_tolerance : float
        Largest allowed ``sum |v - half(v)| / sum |v|`` of any one channel.

    Returns
    -------
    (dtype, reason, rel_error) : ``('half' | 'float', text, float)``
    """
    # Checked per channel: a lightmap's unit direction channels would otherwise
    # hide irradiance channels whose tiny values half floats flush to zero.
    vmax = 0.0
    rel = 0.0
    for a in arrays:
        a64 = np.asarray(a, dtype=np.float64)
        if a64.size == 0:
            continue
        amax = float(np.max(np.abs(a64)))
        vmax = max(vmax, amax)
        if vmax > HALF_MAX:
            break
        total = float(np.sum(np.abs(a64)))
        if total > 0:
            with np.errstate(over="ignore"):
                err = float(np.sum(np.abs(a64 - a64.astype(np.float16).astype(np.float64))))
            rel = max(rel, err / total)
    if vmax > HALF_MAX:
        return "float", f"max |value| {vmax:.6g} exceeds half range {HALF_MAX:g}", float("inf")
    if rel > half_tolerance:
        return "float", (f"half would change a channel's total |value| by {rel:.3g} "
                         f"(> {half_tolerance:g}); values too small for half"), rel
    return "half", "fits half", rel


def write_exr(path, channels: dict, *, half: bool = True, metadata: dict | None = None,
              half_tolerance: float = 1e-3) -> dict:
    """Write named (H, W) float channels to an EXR file, atomically.

    Parameters
    ----------
    path : str or os.PathLike
        Destination; its folder must exist.
    channels : dict[str, (H, W) float array]
        At least one channel; all the same shape; finite.
    half : bool
        Prefer half floats (subject to the half-range policy in the module
        docstring); False always writes float32.
    metadata : dict[str, str | int | float] or None
        Extra header attributes (names must not be OpenEXR's own). Floats are
        stored as EXR ``float`` (32-bit: store exact values as strings), ints
        as ``int``, strings as ``string``; bools become ints.
    half_tolerance : float
        See `choose_pixel_type`.

    Returns
    -------
    dict with ``path`` (str), ``dtype`` (``'half'`` or ``'float'``),
    ``reason`` (str), ``half_rel_error`` (float), ``shape`` ((H, W)).

    Raises
    ------
    ValueError
        Empty, mis-shaped or non-finite channels, or bad metadata (message
        names the image); nothing is written.
    OutputError
        The file could not be written (no partial file is left).
    """
    path = os.fspath(path)
    if not channels:
        raise ValueError(f"{path}: no channels to write")
    arrays = {}
    shape = None
    for name, arr in channels.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"{path}: channel names must be non-empty strings, got {name!r}")
        a = np.asarray(arr)
        if a.ndim != 2 or not np.issubdtype(a.dtype, np.number):
            raise ValueError(f"{path}: channel {name!r} must be a 2-D numeric array, got {a.shape}")
        if shape is None:
            shape = a.shape
        elif a.shape != shape:
            raise ValueError(f"{path}: channel {name!r} has shape {a.shape}, expected {shape}")
        bad = ~np.isfinite(a)
        if np.any(bad):
            raise ValueError(f"{path}: channel {name!r} has {int(bad.sum())} NaN/Inf values")
        arrays[name] = a
    if shape[0] == 0 or shape[1] == 0:
        raise ValueError(f"{path}: empty image {shape}")
    # float32 is the widest EXR float; values beyond it would become Inf.
    for name, a in arrays.items():
        if a.size and float(np.max(np.abs(a.astype(np.float64)))) > np.finfo(np.float32).max:
            raise ValueError(f"{path}: channel {name!r} exceeds the float32 range")

    header_extra = {}
    for key, value in (metadata or {}).items():
        if not isinstance(key, str) or not key or key in _STRUCTURAL:
            raise ValueError(f"{path}: metadata key {key!r} is empty or reserved by OpenEXR")
        if isinstance(value, (bool, np.bool_)):
            value = int(value)
        if isinstance(value, (np.integer, int)):
            value = int(value)
        elif isinstance(value, (np.floating, float)):
            value = float(value)
            if not np.isfinite(value):
                raise ValueError(f"{path}: metadata {key!r} is not finite")
        elif not isinstance(value, str):
            raise ValueError(f"{path}: metadata {key!r} must be str, int or float, "
                             f"got {type(value).__name__}")
        header_extra[key] = value

    if half:
        dtype, reason, rel = choose_pixel_type(arrays.values(), half_tolerance)
    else:
        dtype, reason, rel = "float", "half=False", 0.0
    np_dtype = np.float16 if dtype == "half" else np.float32
    pixels = {k: np.ascontiguousarray(a, dtype=np_dtype) for k, a in arrays.items()}

    exr = _exr()
    header = {"compression": exr.ZIP_COMPRESSION, "type": exr.scanlineimage}
    header.update(header_extra)
    folder, base = os.path.split(os.path.abspath(path))
    tmp = os.path.join(folder, f".{base}.{uuid.uuid4().hex[:12]}.tmp")
    try:
        exr.File(header, pixels).write(tmp)
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.remove(tmp)
        except OSError:
            pass
        if isinstance(exc, Exception) and not isinstance(exc, (ValueError, OutputError)):
            raise OutputError(f"cannot write EXR: {exc}", file=path) from exc
        raise
    return {"path": path, "dtype": dtype, "reason": reason, "half_rel_error": rel,
            "shape": tuple(int(s) for s in shape)}


def read_exr(path) -> tuple[dict[str, np.ndarray], dict]:
    """Read every channel of a single-part EXR.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    channels : dict[str, (H, W) float32 array]
        Half channels are widened to float32 (exactly); names as stored.
    metadata : dict
        Header attributes other than OpenEXR's structural ones.

    Raises
    ------
    FileNotFoundError
        No such file.
    ValueError
        Not a readable EXR (message names the file).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(path)
    exr = _exr()
    try:
        f = exr.File(path, separate_channels=True)
        header = f.header()
        chans = f.channels()
    except Exception as exc:  # OpenEXR raises bare RuntimeError / its own errors
        raise ValueError(f"{path}: not a readable EXR file ({exc})") from exc
    out = {name: np.asarray(ch.pixels, dtype=np.float32) for name, ch in chans.items()}
    meta = {k: v for k, v in header.items() if k not in _STRUCTURAL}
    return out, meta
