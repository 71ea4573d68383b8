"""Regenerate the preview reference data (the only way it changes) and the docs' pictures.

    python scripts/make_reference_images.py            # tests/data/cornell_preview.exr
    python scripts/make_reference_images.py --docs     # also docs/images/*.png

The reference is the Cornell box (stages/cornell_box.usda) baked at draft quality
(stage seed, so deterministic) and rendered by ``render_preview`` at 160 x 120
from ``CORNELL_CAMERA``, stored as a linear half-float EXR. tests/test_cli_runtime.py
bakes and renders the same way (it imports ``REFERENCE`` from here) and compares
the two tone-mapped with the reference's exposure.

The docs' pictures are made with the ``uberbake`` command line itself (bake at draft,
then ``uberbake preview``), each <= 640 x 480.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CORNELL = os.path.join(REPO, "stages", "cornell_box.usda")
LEVEL = os.path.join(REPO, "stages", "level", "level.usda")
REFERENCE_PATH = os.path.join(REPO, "tests", "data", "cornell_preview.exr")
#: The classic view through the open side of the box (+x on the left).
CORNELL_CAMERA = dict(eye=(2.78, 2.73, -8.0), target=(2.78, 2.73, 2.8), up=(0.0, 1.0, 0.0), fov_deg=39.3)
REFERENCE = dict(stage=CORNELL, quality="draft", width=160, height=120, camera=CORNELL_CAMERA)
DOC_IMAGES = os.path.join(REPO, "docs", "images")


def render_reference(folder: str):
    """Bake the Cornell box into ``folder`` and render the reference view: (120, 160, 3) float32."""
    import uberbake  # noqa: F401
    from uberbake.bake.pipeline import bake_stage
    from uberbake.runtime.preview import render_preview
    from uberbake.usd_io.read_bake import load_bake

    out = os.path.join(folder, "cornell_bake.usda")
    bake_stage(REFERENCE["stage"], out, quality=REFERENCE["quality"])
    return render_preview(load_bake(out), camera=REFERENCE["camera"], width=REFERENCE["width"],
                          height=REFERENCE["height"])


def make_reference() -> None:
    from uberbake.images import write_exr

    with tempfile.TemporaryDirectory() as d:
        img = render_reference(d)
    os.makedirs(os.path.dirname(REFERENCE_PATH), exist_ok=True)
    write_exr(REFERENCE_PATH, {c: img[..., i] for i, c in enumerate("RGB")}, half=True,
              metadata={"uberbakeReference": "cornell_box draft, scripts/make_reference_images.py"})
    print(REFERENCE_PATH)


def make_docs() -> None:
    from uberbake.cli import main

    os.makedirs(DOC_IMAGES, exist_ok=True)
    with tempfile.TemporaryDirectory() as d:
        cb, lv = os.path.join(d, "cornell.usda"), os.path.join(d, "level.usda")
        for stage, out in ((CORNELL, cb), (LEVEL, lv)):
            if main(["bake", stage, "-o", out, "--quality", "draft", "-q"]) != 0:
                sys.exit(f"bake of {stage} failed")
        runs = [
            [cb, "-o", os.path.join(DOC_IMAGES, "cornell_preview.png"), "--width", "400", "--height", "300"],
            [lv, "-o", os.path.join(DOC_IMAGES, "level_preview.png"), "--back-faces", "cull",
             "--width", "480", "--height", "360"],
            [lv, "-o", os.path.join(DOC_IMAGES, "level_alarm.png"), "--back-faces", "cull",
             "--width", "480", "--height", "360",
             "--weights", "Hall_Ceiling=0,Storage_Ceiling=0,Storage_Alarm=1"],
            [lv, "-o", os.path.join(DOC_IMAGES, "level_sheet.png"), "--back-faces", "cull", "--sets-sheet",
             "--width", "192", "--height", "128"],
        ]
        for args in runs:
            if main(["preview", *args]) != 0:
                sys.exit(f"preview {args} failed")
    # the sheet is what the docs show; the single 192x128 frame next to it is not needed
    os.remove(os.path.join(DOC_IMAGES, "level_sheet.png"))


def main_(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--docs", action="store_true", help="also render docs/images/*.png")
    args = ap.parse_args(argv)
    make_reference()
    if args.docs:
        make_docs()
    return 0


if __name__ == "__main__":
    sys.exit(main_())
