"""Preview renderer: the level's triangles, shaded with its materials and baked lightmaps.

Rasterises the flat world-space triangles of a `BakeData` through moderngl
(headless EGL, OpenGL 4.3; Mesa llvmpipe works) and returns a linear radiance
image. Per fragment: irradiance ``E`` from the lightmap page of the triangle
(bilinear, GL_LINEAR, pixel centres at +0.5 and clamp-to-edge as
`uberbake.query.bilinear`), decoded by ``runtime_glsl/decode.glsl`` for the
interpolated surface normal, and outgoing radiance ``albedo / pi * E +
emissive``. Details and conventions: docs/preview.md.

``save_png`` tone-maps (exposure, then the sRGB OETF) to 8-bit PNG with
OpenImageIO; ``contact_sheet`` tiles images with optional labels.
"""
from __future__ import annotations

import os
import uuid

import numpy as np

from uberbake.errors import OutputError, UberBakeError

__all__ = ["DEFAULT_ALBEDO", "AUTO_VIEWS", "camera_auto", "camera_matrices", "vertex_data", "render_preview",
           "render_sets_sheet", "tone_map", "save_png", "contact_sheet"]

#: Albedo of triangles whose material index is -1 (BakeScene convention).
DEFAULT_ALBEDO = 0.5
_AHD_SLOTS = (("A.R", "A.G", "A.B"), ("En.R", "En.G", "En.B"), ("D.X", "D.Y", "D.Z"))
_AHD_UNIFORMS = ("lm_a", "lm_en", "lm_d")


# ---------------------------------------------------------------- camera

def camera_auto(bounds_min, bounds_max, up_axis: str = "Y", *, fov_deg: float = 45.0,
                azimuth_deg: float = 35.0, elevation_deg: float = 30.0) -> dict:
    """A 3/4 view framing an axis-aligned box.

    The eye looks at the box centre from ``azimuth_deg`` around the up axis
    (0: from +Z for Y-up, from -Y for Z-up; positive towards +X) and
    ``elevation_deg`` above the horizontal, 1.05x as far as needed for the
    box's bounding sphere to fit the vertical field of view.

    Parameters
    ----------
    bounds_min, bounds_max : (3,) float
    up_axis : 'Y' | 'Z'

    Returns
    -------
    dict(eye=(3,), target=(3,), up=(3,), fov_deg=float)
    """
    lo = np.asarray(bounds_min, np.float64)
    hi = np.asarray(bounds_max, np.float64)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(hi < lo):
        lo, hi = np.full(3, -1.0), np.full(3, 1.0)
    centre = 0.5 * (lo + hi)
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-6)
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    horiz_a, horiz_b, vert = np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)
    if str(up_axis).upper() == "Z":
        direction, up = np.array([horiz_a, -horiz_b, vert]), np.array([0.0, 0.0, 1.0])
    else:
        direction, up = np.array([horiz_a, vert, horiz_b]), np.array([0.0, 1.0, 0.0])
    dist = radius / np.sin(np.radians(fov_deg) / 2.0) * 1.05
    return dict(eye=centre + dist * direction, target=centre, up=up, fov_deg=float(fov_deg))


def camera_matrices(camera: dict, width: int, height: int, bounds_min, bounds_max):
    """(clip_from_world (4, 4) float64 column-vector convention, near, far).

    ``camera``: eye, target, up (3,) world space; fov_deg vertical field of
    view in degrees; optional near, far (default: fitted to the bounds).
    """
    try:
        eye = np.asarray(camera["eye"], np.float64).reshape(3)
        target = np.asarray(camera["target"], np.float64).reshape(3)
        up = np.asarray(camera.get("up", (0.0, 1.0, 0.0)), np.float64).reshape(3)
        fov = float(camera.get("fov_deg", 45.0))
    except (KeyError, TypeError, ValueError) as e:
        raise UberBakeError(f"bad camera {camera!r}: needs eye, target, up (3 floats each) and fov_deg ({e})")
    fwd = target - eye
    if not (np.all(np.isfinite(fwd)) and np.all(np.isfinite(up))) or np.linalg.norm(fwd) < 1e-12:
        raise UberBakeError(f"bad camera: eye {eye} and target {target} must be finite and distinct")
    if not 0.0 < fov < 180.0:
        raise UberBakeError(f"bad camera: fov_deg must be in (0, 180), got {fov}")
    f = fwd / np.linalg.norm(fwd)
    s = np.cross(f, up)
    if np.linalg.norm(s) < 1e-9:            # up parallel to the view direction
        s = np.cross(f, [1.0, 0.0, 0.0] if abs(f[0]) < 0.9 else [0.0, 1.0, 0.0])
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = s, u, -f
    view[:3, 3] = -view[:3, :3] @ eye

    near, far = camera.get("near"), camera.get("far")
    if near is None or far is None:
        lo = np.asarray(bounds_min, np.float64)
        hi = np.asarray(bounds_max, np.float64)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        depth = (corners - eye) @ f
        depth = depth[np.isfinite(depth)]
        far_fit = float(depth.max()) * 1.01 if depth.size and depth.max() > 0 else 1.0
        far = float(far) if far is not None else max(far_fit, 1e-6)
        near_fit = float(depth.min()) * 0.99 if depth.size else 0.0
        near = float(near) if near is not None else max(near_fit, far * 1e-4)
    near, far = float(near), float(far)
    if not 0.0 < near < far:
        raise UberBakeError(f"bad camera: need 0 < near < far, got {near}, {far}")
    t = 1.0 / np.tan(np.radians(fov) / 2.0)
    aspect = width / height
    proj = np.zeros((4, 4))
    proj[0, 0] = t / aspect
    proj[1, 1] = t
    proj[2, 2] = (far + near) / (near - far)
    proj[2, 3] = 2.0 * far * near / (near - far)
    proj[3, 2] = -1.0
    return proj @ view, near, far


# ---------------------------------------------------------------- geometry

def _world_normals(scene) -> np.ndarray:
    """(T, 3, 3) float64 unit world normals per corner (inverse transpose, row vectors)."""
    tv = np.asarray(scene.tri_vertices, np.float64)
    T = tv.shape[0]
    geo = np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0])
    geo_len = np.linalg.norm(geo, axis=1, keepdims=True)
    geo = np.where(geo_len > 0, geo / np.where(geo_len > 0, geo_len, 1.0), [0.0, 0.0, 1.0])
    out = np.repeat(geo[:, None, :], 3, axis=1)
    tri_mesh = np.asarray(scene.tri_mesh)
    for mi, mesh in enumerate(scene.meshes):            # one pass per mesh, vectorised inside
        sel = np.flatnonzero(tri_mesh == mi)
        if sel.size == 0 or mesh.normals is None:
            continue
        M3 = np.asarray(mesh.instances, np.float64)[:, :3, :3]
        det = np.linalg.det(M3)
        safe = np.abs(det) > 1e-300
        inv_t = np.zeros_like(M3)
        inv_t[safe] = np.transpose(np.linalg.inv(M3[safe]), (0, 2, 1))
        n_obj = np.asarray(mesh.normals, np.float64)[np.asarray(scene.tri_local)[sel]]     # (k, 3, 3)
        n_w = np.einsum("kcj,kjd->kcd", n_obj, inv_t[np.asarray(scene.tri_instance)[sel]])
        out[sel] = n_w
    length = np.linalg.norm(out, axis=2, keepdims=True)
    ok = (length > 1e-20) & np.all(np.isfinite(out), axis=2, keepdims=True)
    out = np.where(ok, out / np.where(ok, length, 1.0), geo[:, None, :])
    return out[:T]


def vertex_data(bake_data, page_size, probes=None) -> np.ndarray:
    """Interleaved vertex records of every flat triangle, 3 per triangle.

    Parameters
    ----------
    bake_data : BakeData
    page_size : (W, H) of the (padded) page texture array
    probes : ProbeBake or None
        Probe grids that light the triangles without a lightmap page of meshes that
        receive from a grid (``localGrid`` / ``globalGrid``): their corners get the
        probes' irradiance (``uberbake.probes.query.sample_probes``, 0 where no grid
        answers). None: 0.

    Returns
    -------
    structured (3 T,) array: position (3,) f4, normal (3,) f4, uv (2,) f4,
    page i4, albedo (3,) f4, emissive (3,) f4, irradiance (3,) f4.
    """
    scene = bake_data.scene
    T = scene.n_triangles
    dt = np.dtype([("position", "<f4", 3), ("normal", "<f4", 3), ("uv", "<f4", 2), ("page", "<i4"),
                   ("albedo", "<f4", 3), ("emissive", "<f4", 3), ("irradiance", "<f4", 3)])
    rec = np.zeros((T, 3), dt)
    if T == 0:
        return rec.reshape(-1)
    rec["position"] = scene.tri_vertices
    normals = _world_normals(scene)
    rec["normal"] = normals
    page = np.asarray(bake_data.tri_page, np.int64).reshape(T)
    page = np.where((page >= 0) & (page < len(bake_data.pages)), page, -1)
    if probes is not None and not getattr(probes, "empty", False):
        rec["irradiance"] = _probe_irradiance(scene, page, normals, probes)
    uv = np.asarray(bake_data.tri_uv_px, np.float64).reshape(T, 3, 2) / np.asarray(page_size, np.float64)
    uv = np.where(np.isfinite(uv) & (page >= 0)[:, None, None], uv, 0.0)
    rec["uv"] = uv
    rec["page"] = page[:, None]
    mats = scene.materials
    diffuse = np.array([np.asarray(m.diffuse, np.float64).reshape(3) for m in mats] + [[DEFAULT_ALBEDO] * 3])
    emissive = np.array([np.asarray(m.emissive, np.float64).reshape(3) for m in mats] + [[0.0] * 3])
    mi = np.asarray(scene.tri_material, np.int64).reshape(T)
    mi = np.where((mi >= 0) & (mi < len(mats)), mi, len(mats))     # -1 -> default grey
    rec["albedo"] = np.nan_to_num(diffuse[mi], nan=0.0, posinf=0.0, neginf=0.0)[:, None, :]
    rec["emissive"] = np.nan_to_num(emissive[mi], nan=0.0, posinf=0.0, neginf=0.0)[:, None, :]
    return rec.reshape(-1)


def _probe_irradiance(scene, page, normals, probes) -> np.ndarray:
    """(T, 3, 3) irradiance at the corners of the triangles without a page of grid-lit meshes
    (others 0), from the probe grids, finite and >= 0."""
    from uberbake.probes.query import sample_probes

    out = np.zeros((len(page), 3, 3))
    grid = np.array([m.receive in ("localGrid", "globalGrid") for m in scene.meshes] + [False])
    tm = np.asarray(scene.tri_mesh, np.int64)
    sel = np.flatnonzero((page < 0) & grid[np.where((tm >= 0) & (tm < len(scene.meshes)), tm, -1)])
    if sel.size:
        pts = np.asarray(scene.tri_vertices, np.float64)[sel].reshape(-1, 3)
        E, _ = sample_probes(probes, pts, normals[sel].reshape(-1, 3))
        out[sel] = np.clip(np.nan_to_num(E, nan=0.0, posinf=0.0, neginf=0.0), 0.0, None).reshape(-1, 3, 3)
    return out


# ---------------------------------------------------------------- pages

def _slots(encoding: str, pages: list) -> tuple[tuple, dict]:
    """(channel triples per texture slot, defines) for an encoding."""
    if encoding == "ahd":
        return _AHD_SLOTS, {"UBER_ENCODING_AHD": None}
    if encoding == "sh":
        names = set(pages[0]) if pages else set()
        nc = 9 if "SH8.R" in names else 4
        slots = tuple(tuple(f"SH{c}.{ch}" for ch in "RGB") for c in range(nc))
        return slots, {"UBER_ENCODING_SH": None, "UBER_SH_COEFFS": nc}
    raise UberBakeError(f"preview: unknown lightmap encoding {encoding!r} (expected 'ahd' or 'sh')")


def _page_arrays(pages: list, slots: tuple) -> tuple[list, tuple]:
    """Per slot a (L, H, W, 3) float32 array (pages padded to the largest by edge
    replication, which keeps clamp-to-edge filtering exact), and (W, H)."""
    if not pages:
        return [np.zeros((1, 1, 1, 3), np.float32) for _ in slots], (1, 1)
    shapes = []
    for p, pg in enumerate(pages):
        missing = [c for s in slots for c in s if c not in pg]
        if missing:
            raise UberBakeError(f"preview: lightmap page {p} lacks channels {missing}")
        shp = {np.shape(pg[c]) for s in slots for c in s}
        if len(shp) != 1 or len(next(iter(shp))) != 2:
            raise UberBakeError(f"preview: lightmap page {p} channels must share one (H, W) shape, got {shp}")
        shapes.append(next(iter(shp)))
    H = max(s[0] for s in shapes)
    W = max(s[1] for s in shapes)
    out = []
    for s in slots:
        arr = np.empty((len(pages), H, W, 3), np.float32)
        for p, pg in enumerate(pages):
            img = np.stack([np.asarray(pg[c], np.float32) for c in s], axis=-1)
            img = np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0)
            h, w = img.shape[:2]
            arr[p] = np.pad(img, ((0, H - h), (0, W - w), (0, 0)), mode="edge")
        out.append(arr)
    return out, (W, H)


# ---------------------------------------------------------------- render

#: Candidate views of ``camera='auto'``: (azimuth, elevation) degrees, preferred first.
AUTO_VIEWS = tuple((az, el) for el in (30.0, 0.0) for az in (35.0, 125.0, 215.0, 305.0, 0.0, 90.0, 180.0, 270.0))


class _Renderer:
    """GL objects of one preview: programs, page textures, vertex buffer (released by `release`)."""

    def __init__(self, ctx, encoding: str, arrays: list, defines: dict, verts: np.ndarray, unlit):
        import moderngl

        from uberbake.runtime import glsl

        self.ctx = ctx
        self.objs = []
        self.progs = {}
        for mode, extra in (("radiance", {}), ("coverage", {"UBER_PREVIEW_COVERAGE": None})):
            prog = glsl.program(ctx, "preview.vert.glsl", "preview.frag.glsl", defines={**defines, **extra})
            self.objs.append(prog)
            self.progs[mode] = prog
        prog = self.progs["radiance"]
        if "unlit_irradiance" in prog:
            prog["unlit_irradiance"].value = tuple(float(v) for v in unlit)
        self.textures = []
        for unit, arr in enumerate(arrays):
            L, H, W, _ = arr.shape
            tex = ctx.texture_array((W, H, L), 3, arr.tobytes(), dtype="f4")
            tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            tex.repeat_x = tex.repeat_y = False       # clamp to edge
            self.objs.append(tex)
            self.textures.append(tex)
            if encoding == "ahd" and _AHD_UNIFORMS[unit] in prog:
                prog[_AHD_UNIFORMS[unit]].value = unit
        if encoding == "sh" and "lm_sh" in prog:
            prog["lm_sh"].value = list(range(len(arrays)))
        self.vaos = {}
        if len(verts):
            vbo = ctx.buffer(verts.tobytes())
            self.objs.append(vbo)
            fmt = "3f 3f 2f 1i 3f 3f 3f".split()
            attrs = ["in_position", "in_normal", "in_uv", "in_page", "in_albedo", "in_emissive", "in_irradiance"]
            for mode, p in self.progs.items():
                # Attributes the compiler removed become padding.
                parts = [f if a in p else f"{f[:-1]}x4" for f, a in zip(fmt, attrs)]
                vao = ctx.vertex_array(p, [(vbo, " ".join(parts), *[a for a in attrs if a in p])])
                self.objs.append(vao)
                self.vaos[mode] = vao

    def draw(self, mode: str, clip_from_world: np.ndarray, width: int, height: int,
             cull: bool = False) -> np.ndarray:
        """(height, width, 3) float32, row 0 at the top; ``cull``: back faces are not drawn."""
        import moderngl

        ctx = self.ctx
        prog = self.progs[mode]
        prog["clip_from_world"].write(np.ascontiguousarray(clip_from_world.T, np.float32).tobytes())
        for unit, tex in enumerate(self.textures):
            tex.use(location=unit)
        color = ctx.renderbuffer((width, height), 4, dtype="f4")
        depth = ctx.depth_renderbuffer((width, height))
        fbo = ctx.framebuffer(color_attachments=[color], depth_attachment=depth)
        try:
            fbo.use()
            ctx.viewport = (0, 0, width, height)
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            if cull:
                ctx.front_face = "ccw"
                ctx.cull_face = "back"
                ctx.enable(moderngl.CULL_FACE)
            else:
                ctx.disable(moderngl.CULL_FACE)
            ctx.enable(moderngl.DEPTH_TEST)
            ctx.depth_func = "<"
            if mode in self.vaos:
                self.vaos[mode].render(moderngl.TRIANGLES)
            raw = fbo.read(components=4, dtype="f4", attachment=0)
        finally:
            for o in (fbo, depth, color):
                o.release()
        return np.frombuffer(raw, np.float32).reshape(height, width, 4)[::-1, :, :3].copy()

    def release(self) -> None:
        for o in reversed(self.objs):
            o.release()
        self.objs = []


def _auto_camera(renderer: _Renderer, scene, width: int, height: int, cull: bool = False) -> dict:
    """The first of `AUTO_VIEWS` whose visible front-face coverage is >= 90 % of the best one."""
    up = getattr(scene, "up_axis", "Y")
    w = min(width, 96)
    h = max(1, int(round(w * height / width)))
    cams, scores = [], []
    for az, el in AUTO_VIEWS:
        cam = camera_auto(scene.bounds_min, scene.bounds_max, up, azimuth_deg=az, elevation_deg=el)
        clip, _, _ = camera_matrices(cam, w, h, scene.bounds_min, scene.bounds_max)
        cams.append(cam)
        scores.append(float(renderer.draw("coverage", clip, w, h, cull)[..., 0].sum()))
    best = max(scores)
    return next(c for c, s in zip(cams, scores) if s >= 0.9 * best)


def render_preview(bake_data, *, camera=None, width: int = 640, height: int = 480, weights=None,
                   pages=None, probes=None, unlit_irradiance=0.0, back_faces: str = "black",
                   ctx=None) -> np.ndarray:
    """Render a bake with its materials and baked lighting.

    Parameters
    ----------
    bake_data : uberbake.usd_io.read_bake.BakeData
        Scene, lightmap pages (``encoding`` 'ahd' or 'sh'), per-triangle page
        and atlas pixel coordinates.
    camera : None | 'auto' | dict
        None or 'auto': a 3/4 view of the scene bounds (`camera_auto`); of
        the candidate views `AUTO_VIEWS` the first that sees at least 90 % of
        the best one's visible front faces (so a closed room is seen through
        its open side, not from outside its walls).
        dict(eye, target, up, fov_deg [, near, far]): world-space look-at
        camera, vertical field of view in degrees.
    width, height : int
        Image size in pixels.
    weights : dict or None
        Light-set and door weights {prim path or unique name: float or (3,)}; sets
        not named keep their default weight. The pages are then recombined by the
        GPU runtime (`uberbake.runtime.bake_runtime.BakeRuntime`, sharing ``ctx``)
        from the bake's light-set layer; None or {} shades with ``bake_data.pages``
        (the stored base). Excludes ``pages``; `UberBakeError` for a bake without
        sets or an unknown name.
    pages : list of dict channel -> (H, W) float or None
        Pages to shade with instead of ``bake_data.pages`` (same layout), e.g.
        ``BakeRuntime.pages()``.
    probes : ProbeBake or None
        Probe grids that light the meshes without a lightmap that receive from a
        grid (``localGrid`` / ``globalGrid``), instead of those of ``weights`` (the
        stored base without weights): evaluated per triangle corner
        (``uberbake.probes.query.sample_probes``) and interpolated.
    unlit_irradiance : float or (3,) float
        Irradiance added to triangles without a lightmap (page -1), on top of
        their probes' (0 for meshes no grid lights); 0 draws those black (plus
        their emission).
    back_faces : 'black' | 'cull'
        'black' (default): back faces are drawn black and occlude; 'cull': they are
        not drawn, a cutaway that looks into closed rooms from outside (their outer
        sides are the walls' back faces). 'auto' views are chosen the same way.
    ctx : moderngl.Context or None
        Context to render with (default: a new headless one, released after).

    Returns
    -------
    (height, width, 3) float32 linear radiance, row 0 at the top; background
    and back faces 0. Finite.
    """
    from uberbake.runtime import glsl

    if back_faces not in ("black", "cull"):
        raise UberBakeError(f"preview: back_faces must be 'black' or 'cull', got {back_faces!r}")
    cull = back_faces == "cull"
    if weights and pages is not None:
        raise UberBakeError("preview: weights and pages exclude each other")
    if weights and getattr(bake_data, "sets", None) is None:
        raise UberBakeError("preview: light-set weights given but this bake has no dynamic light sets or doors")
    width, height = int(width), int(height)
    if not (0 < width <= 16384 and 0 < height <= 16384):
        raise UberBakeError(f"preview: image size must be 1..16384, got {width}x{height}")
    scene = bake_data.scene
    pages = list(bake_data.pages if pages is None else pages)
    unlit = np.broadcast_to(np.asarray(unlit_irradiance, np.float64), (3,))
    if not np.all(np.isfinite(unlit)):
        raise UberBakeError("preview: unlit_irradiance must be finite")
    auto = camera is None or (isinstance(camera, str) and camera == "auto")
    if not auto and not isinstance(camera, dict):
        raise UberBakeError(f"preview: camera must be None, 'auto' or a dict, got {camera!r}")
    if not auto:
        clip_from_world, _, _ = camera_matrices(camera, width, height, scene.bounds_min, scene.bounds_max)

    if probes is None:
        from uberbake.query import probes_for_state

        probes = probes_for_state(bake_data, weights)
    slots, defines = _slots(bake_data.encoding, pages)
    arrays, page_size = _page_arrays(pages, slots)
    verts = vertex_data(bake_data, page_size, probes)

    own = ctx is None
    if own:
        ctx = glsl.create_context()
    renderer = None
    try:
        if weights:
            from uberbake.runtime.bake_runtime import BakeRuntime

            with BakeRuntime(bake_data.bake_path, ctx=ctx, data=bake_data) as runtime:
                runtime.set_weights(weights)
                pages = runtime.pages()
            arrays, page_size = _page_arrays(pages, slots)
            verts = vertex_data(bake_data, page_size, probes)
        renderer = _Renderer(ctx, bake_data.encoding, arrays, defines, verts, unlit)
        if auto:
            camera = _auto_camera(renderer, scene, width, height, cull)
            clip_from_world, _, _ = camera_matrices(camera, width, height, scene.bounds_min, scene.bounds_max)
        img = renderer.draw("radiance", clip_from_world, width, height, cull)
    finally:
        if renderer is not None:
            renderer.release()
        if own:
            ctx.release()
    return np.where(np.isfinite(img), img, np.float32(0.0)).astype(np.float32)


def render_sets_sheet(bake_data, *, camera=None, width: int = 320, height: int = 240, unlit_irradiance=0.0,
                      back_faces: str = "black", ctx=None) -> tuple[np.ndarray, list]:
    """A contact sheet of a bake's light sets: the base, then each set or door alone at weight 1.

    Tiles are `render_preview` images of the same camera (see there for the
    parameters), shaded with pages recombined by the GPU runtime
    (`uberbake.runtime.bake_runtime.BakeRuntime`); labels are ``'base'`` and
    ``'<name> (<kind>)'``. Returns (sheet (H', W', 3) float32 from `contact_sheet`,
    labels). `UberBakeError` for a bake without sets.
    """
    from uberbake.query import probes_for_state
    from uberbake.runtime import glsl
    from uberbake.runtime.bake_runtime import BakeRuntime

    if getattr(bake_data, "sets", None) is None:
        raise UberBakeError("sets sheet: this bake has no dynamic light sets or doors", file=bake_data.bake_path)
    own = ctx is None
    if own:
        ctx = glsl.create_context()
    tiles, labels = [], []
    try:
        with BakeRuntime(bake_data.bake_path, ctx=ctx, data=bake_data) as rt:
            for s in [None] + list(rt.sets):
                w = {o.path: (1.0 if s is not None and o.index == s.index else 0.0) for o in rt.sets}
                rt.set_weights(w)
                tiles.append(render_preview(bake_data, camera=camera, width=width, height=height,
                                            pages=rt.pages(), probes=probes_for_state(bake_data, w),
                                            unlit_irradiance=unlit_irradiance, back_faces=back_faces, ctx=ctx))
                labels.append("base" if s is None else f"{s.name} ({s.kind})")
    finally:
        if own:
            ctx.release()
    return contact_sheet(tiles, labels), labels


# ---------------------------------------------------------------- images

_LUMA = np.array([0.2126, 0.7152, 0.0722])


def auto_exposure(img: np.ndarray) -> float:
    """Linear scale mapping the 99th percentile luminance of lit pixels to 1 (1 if none)."""
    lum = np.asarray(img, np.float64)[..., :3] @ _LUMA
    lum = lum[np.isfinite(lum) & (lum > 0)]
    if lum.size == 0:
        return 1.0
    p = float(np.percentile(lum, 99.0))
    return 1.0 / p if p > 0 else 1.0


def tone_map(img: np.ndarray, exposure="auto") -> np.ndarray:
    """(H, W, 3) linear radiance -> (H, W, 3) uint8: times exposure, clip, sRGB OETF, round."""
    x = np.asarray(img, np.float64)
    if x.ndim != 3 or x.shape[-1] < 3:
        raise UberBakeError(f"tone_map: image must be (H, W, 3), got {x.shape}")
    k = auto_exposure(x) if (isinstance(exposure, str) and exposure == "auto") else float(exposure)
    if not (np.isfinite(k) and k >= 0):
        raise UberBakeError(f"tone_map: exposure must be 'auto' or a finite number >= 0, got {exposure!r}")
    v = np.clip(np.nan_to_num(x[..., :3] * k, nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
    srgb = np.where(v <= 0.0031308, 12.92 * v, 1.055 * np.power(v, 1.0 / 2.4) - 0.055)
    return np.round(srgb * 255.0).astype(np.uint8)


def save_png(img: np.ndarray, path, exposure="auto") -> float:
    """Tone-map ``img`` (see `tone_map`) and write an 8-bit sRGB PNG with OpenImageIO.

    Written to a temporary file in the destination folder, then renamed: a
    failure leaves no partial file (and an older file untouched); it raises
    `uberbake.errors.OutputError`. Returns the linear exposure used.
    """
    import OpenImageIO as oiio

    k = auto_exposure(img) if (isinstance(exposure, str) and exposure == "auto") else float(exposure)
    px = tone_map(img, k)
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise OutputError("folder does not exist", file=path)
    tmp = os.path.join(folder, f".{os.path.basename(path)}.{uuid.uuid4().hex[:12]}.tmp.png")
    try:
        h, w = px.shape[:2]
        spec = oiio.ImageSpec(w, h, 3, oiio.UINT8)
        spec.attribute("oiio:ColorSpace", "sRGB")
        out = oiio.ImageOutput.create(tmp)
        if out is None or not out.open(tmp, spec):
            raise OutputError(f"cannot write PNG: {oiio.geterror() or (out.geterror() if out else '')}", file=path)
        ok = out.write_image(np.ascontiguousarray(px))
        err = out.geterror()
        out.close()
        if not ok:
            raise OutputError(f"cannot write PNG: {err}", file=path)
        os.replace(tmp, path)
    except OutputError:
        raise
    except OSError as e:
        raise OutputError(f"cannot write PNG: {e}", file=path) from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return k


def contact_sheet(images: list, labels: list | None = None, *, columns: int | None = None,
                  gap: int = 4) -> np.ndarray:
    """Tile (H, W, 3) images into one (H', W', 3) float32 image, row-major.

    Tiles are padded (with 0) to the largest image; ``columns`` defaults to
    ceil(sqrt(n)). With ``labels`` each tile gets a strip above it with its
    label drawn by OpenImageIO (text value: the sheet's 99th percentile
    luminance, so it reads white after auto exposure); where no font is
    available the strips stay empty.
    """
    if not images:
        raise UberBakeError("contact_sheet: no images")
    imgs = [np.asarray(im, np.float32)[..., :3] for im in images]
    if any(im.ndim != 3 for im in imgs):
        raise UberBakeError("contact_sheet: images must be (H, W, 3)")
    if labels is not None and len(labels) != len(imgs):
        raise UberBakeError(f"contact_sheet: {len(imgs)} images but {len(labels)} labels")
    n = len(imgs)
    cols = int(columns) if columns else int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    th = max(im.shape[0] for im in imgs)
    tw = max(im.shape[1] for im in imgs)
    strip = 20 if labels is not None else 0
    cell_h, cell_w = th + strip + gap, tw + gap
    sheet = np.zeros((rows * cell_h - gap, cols * cell_w - gap, 3), np.float32)
    for i, im in enumerate(imgs):
        r, c = divmod(i, cols)
        y, x = r * cell_h + strip, c * cell_w
        sheet[y:y + im.shape[0], x:x + im.shape[1]] = np.nan_to_num(im, nan=0.0, posinf=0.0, neginf=0.0)
    if labels is not None:
        value = 1.0 / auto_exposure(sheet)
        for i, text in enumerate(labels):
            r, c = divmod(i, cols)
            _draw_label(sheet, r * cell_h, c * cell_w, tw, strip, str(text), value)
    return sheet


def _draw_label(sheet, y, x, w, h, text, value) -> None:
    """Draw text into sheet[y:y+h, x:x+w] (in place); silently nothing without a font."""
    try:
        import OpenImageIO as oiio

        buf = oiio.ImageBuf(oiio.ImageSpec(w, h, 1, oiio.FLOAT))
        if not oiio.ImageBufAlgo.render_text(buf, 2, h - 5, text, max(h - 6, 8)):
            return
        mask = np.asarray(buf.get_pixels(oiio.FLOAT), np.float32).reshape(h, w)
    except Exception:   # no OpenImageIO text support or no font: labels are optional
        return
    region = sheet[y:y + h, x:x + w]
    region[:] = np.maximum(region, mask[:, :, None] * np.float32(value))
