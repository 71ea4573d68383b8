"""The ``uberbake`` command line, in the usdcat tradition.

Data goes to stdout, diagnostics and progress to stderr. Exit codes: 0 success,
1 an input (or output) problem, 2 usage. Every library error is an
``uberbake.errors.UberBakeError`` and is turned into one line here; no Python
traceback reaches a user for an input problem. ``pxr`` and the heavy modules are
imported inside the command functions so that ``--help`` is instant.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

PROG = "uberbake"


class Progress:
    """Progress reporter for the library's ``progress(stage, done, total)`` callback.

    Draws a bar on stderr when it is a terminal (and not ``-q``), and keeps the
    wall time of each stage for the summary printed at the end.
    """

    def __init__(self, enabled: bool, stream=None):
        self.stream = stream or sys.stderr
        self.enabled = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.times: dict[str, float] = {}
        self._stage = None
        self._t0 = time.perf_counter()
        self._last_draw = 0.0

    def __call__(self, stage: str, done: float = 0.0, total: float = 1.0) -> None:
        now = time.perf_counter()
        if stage != self._stage:
            self._close(now)
            self._stage, self._t0 = stage, now
        if self.enabled and (now - self._last_draw > 0.1 or done >= total):
            frac = 0.0 if total <= 0 else min(1.0, done / total)
            bar = "#" * int(frac * 30)
            self.stream.write(f"\r{stage:<14} [{bar:<30}] {frac * 100:5.1f}%")
            self.stream.flush()
            self._last_draw = now

    def _close(self, now: float) -> None:
        if self._stage is not None:
            self.times[self._stage] = self.times.get(self._stage, 0.0) + now - self._t0
            if self.enabled:
                self.stream.write("\n")

    def finish(self) -> dict:
        self._close(time.perf_counter())
        self._stage = None
        return self.times


def _err(cmd: str, message: str) -> None:
    sys.stderr.write(f"{PROG} {cmd}: error: {message}\n")


def _warn(cmd: str, message: str) -> None:
    sys.stderr.write(f"{PROG} {cmd}: warning: {message}\n")


# --------------------------------------------------------------------------- inspect
def cmd_inspect(args) -> int:
    import uberbake  # noqa: F401  registers the plugin before any stage opens
    from uberbake.describe import describe_scene, format_describe
    from uberbake.describe_bake import describe_bake, format_bake, is_bake_layer

    if is_bake_layer(args.stage):
        info = describe_bake(args.stage)
        sys.stdout.write((json.dumps(info, indent=2, sort_keys=True) if args.json else format_bake(info)) + "\n")
        return 0
    from uberbake.settings import resolve_settings
    from uberbake.usd_io.read import read_stage

    scene = read_stage(args.stage, load_payloads=not args.no_payloads, strict=args.strict)
    settings = resolve_settings(scene.settings, args.quality)
    info = describe_scene(scene, settings)
    if args.json:
        sys.stdout.write(json.dumps(info, indent=2, sort_keys=True, default=_json_default) + "\n")
    else:
        sys.stdout.write(format_describe(info) + "\n")
    for d in scene.diagnostics:
        (_err if d.severity == "error" else _warn)("inspect", f"{args.stage}: <{d.prim}>: {d.message}")
    return 0


def _json_default(o):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o).__name__)


# --------------------------------------------------------------------------- validate
def cmd_validate(args) -> int:
    import uberbake  # noqa: F401
    from uberbake.usd_io.validate import has_errors, validate_stage

    issues = validate_stage(args.stage)
    for i in issues:
        stream = sys.stdout
        stream.write(f"{i.severity}: {args.stage}: <{i.prim}>: {i.message} [{i.validator}]\n")
    n_err = sum(1 for i in issues if i.severity == "error")
    sys.stderr.write(f"{PROG} validate: {n_err} error(s), {len(issues) - n_err} warning(s)\n")
    return 1 if has_errors(issues) else 0


# --------------------------------------------------------------------------- bake
def cmd_bake(args) -> int:
    import uberbake  # noqa: F401
    from uberbake.bake.pipeline import bake_stage

    progress = Progress(enabled=not args.quiet)
    report = bake_stage(
        args.stage, args.out,
        quality=args.quality, samples=args.samples, bounces=args.bounces, seed=args.seed,
        texels_per_metre=args.texelsPerUnit, encoding=args.encoding, lit=args.lit,
        strict=args.strict, load_payloads=not args.no_payloads, progress=progress,
        memory_budget_gib=args.memory_budget,
    )
    times = progress.finish()
    if not args.quiet:
        sys.stderr.write(report.summary(times) + "\n")
    for d in report.diagnostics:
        _warn("bake", f"{args.stage}: <{d.prim}>: {d.message}")
    return 0


# --------------------------------------------------------------------------- sample
def cmd_sample(args) -> int:
    import numpy as np

    import uberbake  # noqa: F401
    from uberbake.errors import UberBakeError
    from uberbake.query import open_bake, parse_weights

    try:
        pts = np.load(args.points, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise UberBakeError(f"cannot read points: {e}", file=args.points)
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 6:
        raise UberBakeError(f"expected an (n, 6) array of x y z nx ny nz, got shape {pts.shape}", file=args.points)
    if not np.isfinite(pts).all():
        raise UberBakeError("points contain NaN or Inf", file=args.points)
    if args.base and args.weights:
        _err("sample", "--base and --weights exclude each other")
        return 2
    bake = open_bake(args.bake)
    weights = parse_weights(args.weights) if args.weights else None
    res = bake.sample(pts[:, :3], pts[:, 3:], weights=weights, base_only=args.base)
    if args.out:
        np.save(args.out, res.irradiance)
    if args.json or not args.out:
        out = [{"irradiance": [float(x) for x in res.irradiance[i]], "source": str(res.source[i])}
               for i in range(len(pts))]
        sys.stdout.write(json.dumps(out) + "\n")
    return 0


# --------------------------------------------------------------------------- blend
def _runtime_state(cmd: str, args, data, ctx):
    """Pages of the state asked by --weights/--base, and the runtime's report (None: stored pages)."""
    from uberbake.errors import BakeInputError
    from uberbake.query import parse_weights
    from uberbake.runtime.bake_runtime import BakeRuntime

    weights = parse_weights(args.weights) if args.weights else None
    if data.sets is None:
        if weights:
            raise BakeInputError("this bake has no dynamic light sets or doors to weight", file=args.bake)
        return list(data.pages), None
    if args.base:
        return list(data.pages), None
    with BakeRuntime(args.bake, ctx=ctx, data=data) as rt:
        rt.set_weights(weights)
        first = rt.initial_report
        rep = rt.update()
        sys.stderr.write(f"{PROG} {cmd}: {len(rt.sets)} set(s), {rt.combos.n_combinations} combination(s); "
                         f"load state: {_dispatched(first)}; --weights: {_dispatched(rep)}\n")
        return rt.pages(), rep


def _dispatched(rep) -> str:
    return (f"{len(rep.dispatched_combinations)} combination(s) in {rep.dispatches} dispatch(es), "
            f"{rep.receivers_written:,} texels written")


def cmd_blend(args) -> int:
    import os

    import uberbake  # noqa: F401
    from uberbake.errors import OutputError
    from uberbake.images import write_exr
    from uberbake.runtime import create_context
    from uberbake.usd_io.read_bake import load_bake

    if args.base and args.weights:
        _err("blend", "--base and --weights exclude each other")
        return 2
    out = args.out
    if os.path.exists(out) and not os.path.isdir(out):
        raise OutputError("output exists and is not a folder", file=out)
    data = load_bake(args.bake)
    if data.sets is None and not args.weights:
        _warn("blend", f"{args.bake}: no dynamic light sets or doors; writing the base pages")
        pages = list(data.pages)
        ctx = None
    else:
        ctx = create_context() if not args.base else None
        try:
            pages, _ = _runtime_state("blend", args, data, ctx)
        finally:
            if ctx is not None:
                ctx.release()
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        raise OutputError(f"cannot create output folder: {e.strerror}", file=out)
    stem = os.path.splitext(os.path.basename(args.bake))[0]
    meta = {"uberbakeEncoding": data.encoding, "uberbakeBake": os.path.basename(args.bake),
            "uberbakeWeights": args.weights or ("base" if args.base else "default")}
    for p, page in enumerate(pages):
        path = os.path.join(out, f"{stem}.page{p}.exr")
        write_exr(path, page, half=not args.float, metadata=meta)
        sys.stdout.write(path + "\n")
    return 0


# --------------------------------------------------------------------------- preview
def cmd_preview(args) -> int:
    import os

    import numpy as np

    import uberbake  # noqa: F401
    from uberbake.errors import OutputError, UberBakeError
    from uberbake.runtime import create_context
    from uberbake.runtime.preview import render_preview, render_sets_sheet, save_png
    from uberbake.usd_io.read_bake import load_bake

    if args.base and args.weights:
        _err("preview", "--base and --weights exclude each other")
        return 2
    if not (0 < args.width <= 16384 and 0 < args.height <= 16384):
        _err("preview", f"--width/--height must be 1..16384, got {args.width}x{args.height}")
        return 2
    exposure = args.exposure
    if exposure != "auto":
        try:
            exposure = float(exposure)
        except ValueError:
            exposure = -1.0
        if not (np.isfinite(exposure) and exposure >= 0):
            _err("preview", f"--exposure must be 'auto' or a number >= 0, got {args.exposure!r}")
            return 2
    folder = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(folder):
        raise OutputError("output folder does not exist", file=args.out)
    data = load_bake(args.bake)
    if args.sets_sheet and data.sets is None:
        raise UberBakeError("--sets-sheet: this bake has no dynamic light sets or doors", file=args.bake)
    camera = "auto"
    if args.camera:
        from uberbake.usd_io.camera import read_bake_camera

        camera = read_bake_camera(data, args.camera)
    unlit = args.unlit_irradiance
    ctx = create_context()
    try:
        pages, _ = _runtime_state("preview", args, data, ctx)
        img = render_preview(data, camera=camera, width=args.width, height=args.height, pages=pages,
                             unlit_irradiance=unlit, back_faces=args.back_faces, ctx=ctx)
        sheet = None
        if args.sets_sheet:
            sheet, _ = render_sets_sheet(data, camera=camera, width=args.width, height=args.height,
                                         unlit_irradiance=unlit, back_faces=args.back_faces, ctx=ctx)
    finally:
        ctx.release()
    k = save_png(img, args.out, exposure)
    sys.stdout.write(args.out + "\n")
    if sheet is not None:
        root, _ = os.path.splitext(args.out)
        sheet_path = root + "_sets.png"
        save_png(sheet, sheet_path, exposure)
        sys.stdout.write(sheet_path + "\n")
    sys.stderr.write(f"{PROG} preview: {args.width}x{args.height}, exposure {k:.4g}\n")
    return 0


# --------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Bake lightmaps and light grids for USD stages, "
                                "with run-time switchable light sets and doors.")
    p.add_argument("--version", action="version", version=f"{PROG} 0.1.0")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    def common_stage(sp):
        sp.add_argument("stage", metavar="STAGE", help="USD stage to read (any format USD opens)")
        sp.add_argument("--strict", action="store_true",
                        help="treat unresolvable references/payloads as errors (default: warnings)")
        sp.add_argument("--no-payloads", action="store_true", help="do not load payloads (default: load all)")

    sp = sub.add_parser("inspect", help="print what a bake of STAGE would see",
                        description="Print what a bake would see: meshes, triangles, instances, lights with "
                        "their radiance, light sets, doors, probe volumes, estimated texels.")
    common_stage(sp)
    sp.add_argument("--json", action="store_true", help="print one JSON object on stdout (keys in docs/cli.md)")
    sp.add_argument("--quality", choices=["draft", "medium", "high", "ultra"], default=None,
                    help="preset used for the estimates (default: the stage's, else medium)")
    sp.set_defaults(func=cmd_inspect)

    sp = sub.add_parser("validate", help="run USD's and UberBake's validators on STAGE",
                        description="Run USD's validators plus UberBake's; exit 1 when any error is found.")
    sp.add_argument("stage", metavar="STAGE")
    sp.set_defaults(func=cmd_validate)

    sp = sub.add_parser("bake", help="bake STAGE into a bake layer (+ EXR lightmaps)",
                        description="Bake lightmaps for STAGE and write an over-layer OUT (.usda or .usdc) "
                        "with EXR images in a folder next to it. Options override the stage's "
                        "UberBakeSettings, which override the quality preset.")
    common_stage(sp)
    sp.add_argument("-o", "--out", required=True, metavar="OUT", help="bake layer to write (.usda/.usdc)")
    sp.add_argument("--quality", choices=["draft", "medium", "high", "ultra"], default=None,
                    help="quality preset (default: the stage's, else medium)")
    sp.add_argument("--samples", type=int, default=None, metavar="N", help="gather rays per texel (default: preset)")
    sp.add_argument("--bounces", type=int, default=None, metavar="K", help="maximum indirect bounces (default: preset)")
    sp.add_argument("--seed", type=int, default=None, metavar="S", help="random seed (default: stage's, else 0)")
    sp.add_argument("--texelsPerUnit", type=float, default=None, metavar="X",
                    help="lightmap texels per metre (default: preset; scaled by metersPerUnit)")
    sp.add_argument("--encoding", choices=["ahd", "sh"], default=None, help="lightmap encoding (default: ahd)")
    sp.add_argument("--lit", action="store_true",
                    help="also write OUT's sibling *_lit.usda that sublayers [bake, stage]")
    sp.add_argument("--memory-budget", type=float, default=None, metavar="GIB",
                    help="refuse bakes whose estimated peak memory exceeds this (default: 16 GiB)")
    sp.add_argument("-q", "--quiet", action="store_true", help="no progress or summary on stderr")
    sp.set_defaults(func=cmd_bake)

    sp = sub.add_parser("sample", help="evaluate a bake at world-space points",
                        description="Evaluate the baked irradiance at points with normals, the way the run "
                        "time would, and say which storage answered.")
    sp.add_argument("bake", metavar="BAKE", help="bake layer written by 'uberbake bake'")
    sp.add_argument("--points", required=True, metavar="P.npy", help="(n, 6) float array: x y z nx ny nz")
    sp.add_argument("-o", "--out", metavar="OUT.npy", help="write (n, 3) irradiance here")
    sp.add_argument("--json", action="store_true", help="print per-point results as JSON (default without -o)")
    sp.add_argument("--weights", metavar="NAME=W[,NAME=W...]",
                    help="light-set and door weights, W or r:g:b; NAME is the prim path or the name where "
                    "unique; sets not named keep their default weight (doors: default opening)")
    sp.add_argument("--base", action="store_true",
                    help="evaluate the base alone (every dynamic set off, every door closed)")
    sp.set_defaults(func=cmd_sample)

    def weights_opt(sp):
        sp.add_argument("--weights", metavar="NAME=W[,NAME=W...]",
                        help="light-set and door weights, W (>= 0) or r:g:b; NAME is the prim path or the name "
                        "where unique; sets not named keep their default weight (doors: default opening)")
        sp.add_argument("--base", action="store_true",
                        help="the base alone (every dynamic set off, every door closed: the stored EXR pages)")

    sp = sub.add_parser("blend", help="write the lightmaps of BAKE for a state of its light sets",
                        description="Recombine BAKE's lightmaps for light-set and door weights on the GPU "
                        "runtime (OpenGL 4.3 compute) and write one EXR per page into DIR (created if "
                        "missing), named STEM.pageN.exr, with the bake's channel layout. A bake without "
                        "sets writes its base pages (with a warning) unless --weights is given (error).")
    sp.add_argument("bake", metavar="BAKE", help="bake layer written by 'uberbake bake'")
    sp.add_argument("-o", "--out", required=True, metavar="DIR", help="folder for the EXR pages")
    weights_opt(sp)
    sp.add_argument("--float", action="store_true",
                    help="write float32 channels (default: half where the bake's half policy allows)")
    sp.set_defaults(func=cmd_blend)

    sp = sub.add_parser("preview", help="render a PNG of BAKE with its materials and baked lighting",
                        description="Render BAKE (rasterised, headless OpenGL 4.3) shaded with its lightmaps "
                        "for a state of its light sets (default: every set at its default weight) and "
                        "write an 8-bit sRGB PNG.")
    sp.add_argument("bake", metavar="BAKE", help="bake layer written by 'uberbake bake'")
    sp.add_argument("-o", "--out", required=True, metavar="FRAME.png", help="PNG to write (its folder must exist)")
    view = sp.add_mutually_exclusive_group()
    view.add_argument("--camera", metavar="PRIM",
                      help="a UsdGeom.Camera of the lit composition [BAKE, level] (vertical field of view "
                      "from focalLength and verticalAperture)")
    view.add_argument("--view", choices=["auto"], default=None,
                      help="automatic 3/4 view that sees the most front faces (default)")
    weights_opt(sp)
    sp.add_argument("--sets-sheet", action="store_true",
                    help="also write FRAME_sets.png: the base, then each set or door alone at weight 1")
    sp.add_argument("--width", type=int, default=640, metavar="W", help="image width (default: 640)")
    sp.add_argument("--height", type=int, default=480, metavar="H", help="image height (default: 480)")
    sp.add_argument("--exposure", default="auto", metavar="X",
                    help="linear exposure multiplier, or 'auto' (99th percentile to white; default)")
    sp.add_argument("--unlit-irradiance", type=float, default=0.0, metavar="E",
                    help="irradiance of surfaces without a lightmap (probe-lit, receive none); default 0")
    sp.add_argument("--back-faces", choices=["black", "cull"], default="black",
                    help="'black': drawn black, they occlude (default); 'cull': not drawn, a cutaway that "
                    "sees into closed rooms from outside (also used to choose --view auto)")
    sp.set_defaults(func=cmd_preview)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    from uberbake.errors import UberBakeError

    try:
        return int(args.func(args))
    except UberBakeError as e:
        _err(args.command, str(e))
        return 1
    except KeyboardInterrupt:
        _err(args.command, "interrupted; no partial output was left")
        return 130
    except Exception as e:  # a bug, not an input problem: say so, keep the trace on request
        import os
        import traceback

        if os.environ.get("UBERBAKE_DEBUG"):
            traceback.print_exc()
        _err(args.command, f"internal error ({type(e).__name__}: {e}); please report it "
                           "(set UBERBAKE_DEBUG=1 for the traceback)")
        return 1


if __name__ == "__main__":
    sys.exit(main())
