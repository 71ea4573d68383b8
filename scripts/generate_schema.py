#!/usr/bin/env python
"""Regenerate the UberBake USD plugin (usd_plugins/) from schemas/schema.usda.

    python scripts/generate_schema.py           # rewrite usd_plugins/plugInfo.json, generatedSchema.usda
    python scripts/generate_schema.py --check   # exit 1 if the checked-in files are stale

The generator is USD's own ``usdGenSchema`` (shipped in usd-core; needs jinja2).
``skipCodeGeneration`` in schema.usda makes it write only plugInfo.json and
generatedSchema.usda. Two things are done around it:

* it runs in a child process with ``USD_DISABLE_PRIM_DEFINITIONS_FOR_USDGENSCHEMA=1``
  set before ``pxr`` is imported: ``python -m pxr.Usd.usdGenSchema`` imports
  ``pxr.Usd`` (and builds prim definitions) before the module sets that variable
  itself, and then fails on this schema with "ERROR: list index out of range";
* the CMake placeholders it leaves in plugInfo.json are replaced with
  LibraryPath "", ResourcePath ".", Root "." (the files sit side by side).

Exit codes: 0 done / up to date, 1 stale (``--check``), 2 the generator failed.
"""
from __future__ import annotations

import argparse
import difflib
import os
import pathlib
import subprocess
import sys
import tempfile

REPO = pathlib.Path(__file__).resolve().parents[1]
SCHEMA = REPO / "schemas" / "schema.usda"
PLUGIN_DIR = REPO / "usd_plugins"
GENERATED = ("plugInfo.json", "generatedSchema.usda")
PLACEHOLDERS = {
    "@PLUG_INFO_LIBRARY_PATH@": "",
    "@PLUG_INFO_RESOURCE_PATH@": ".",
    "@PLUG_INFO_ROOT@": ".",
}


def generate(schema: pathlib.Path, out_dir: pathlib.Path) -> None:
    """Run usdGenSchema on ``schema`` into ``out_dir`` and fix up plugInfo.json.

    Raises RuntimeError (with the generator's output) when it fails.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, USD_DISABLE_PRIM_DEFINITIONS_FOR_USDGENSCHEMA="1")
    env.pop("PXR_PLUGINPATH_NAME", None)  # never let an installed copy of our plugin in
    with tempfile.TemporaryDirectory(prefix="uberbake-gen-") as tmp:
        # Generate into a scratch folder: usdGenSchema also merges with what is
        # already in its output folder, which must not influence the result.
        proc = subprocess.run(
            [sys.executable, "-m", "pxr.Usd.usdGenSchema", str(schema), tmp],
            env=env, cwd=tmp, capture_output=True, text=True,
        )
        tmp_dir = pathlib.Path(tmp)
        missing = [n for n in GENERATED if not (tmp_dir / n).is_file()]
        if proc.returncode != 0 or missing:
            raise RuntimeError(
                f"usdGenSchema failed (exit {proc.returncode}, missing {missing}):\n"
                + proc.stdout + proc.stderr
            )
        for name in GENERATED:
            text = (tmp_dir / name).read_text()
            if name == "plugInfo.json":
                for key, value in PLACEHOLDERS.items():
                    text = text.replace(key, value)
            (out_dir / name).write_text(text)


def stale_files(schema: pathlib.Path, plugin_dir: pathlib.Path) -> dict[str, str]:
    """Return {file name: unified diff} for generated files that differ from a fresh run."""
    with tempfile.TemporaryDirectory(prefix="uberbake-check-") as tmp:
        fresh_dir = pathlib.Path(tmp)
        generate(schema, fresh_dir)
        stale = {}
        for name in GENERATED:
            fresh = (fresh_dir / name).read_text()
            current_path = plugin_dir / name
            current = current_path.read_text() if current_path.is_file() else ""
            if fresh != current:
                stale[name] = "".join(difflib.unified_diff(
                    current.splitlines(True), fresh.splitlines(True),
                    fromfile=f"{current_path} (checked in)", tofile=f"{name} (fresh)", n=1,
                ))
        return stale


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="generate_schema",
        description="Regenerate usd_plugins/ from schemas/schema.usda with usdGenSchema.",
    )
    parser.add_argument("--check", action="store_true",
                        help="do not write; exit 1 if the checked-in files differ from a fresh generation")
    parser.add_argument("--schema", type=pathlib.Path, default=SCHEMA,
                        help=f"schema source (default: {SCHEMA.relative_to(REPO)})")
    parser.add_argument("--out", type=pathlib.Path, default=PLUGIN_DIR,
                        help=f"plugin folder (default: {PLUGIN_DIR.relative_to(REPO)})")
    args = parser.parse_args(argv)
    try:
        if args.check:
            stale = stale_files(args.schema, args.out)
            for name, diff in stale.items():
                print(f"generate_schema: {args.out / name} is stale", file=sys.stderr)
                sys.stderr.write(diff[:4000])
            if stale:
                print("generate_schema: run `python scripts/generate_schema.py` and commit the result",
                      file=sys.stderr)
                return 1
            return 0
        generate(args.schema, args.out)
    except RuntimeError as exc:
        print(f"generate_schema: {exc}", file=sys.stderr)
        return 2
    for name in GENERATED:
        print(f"generate_schema: wrote {args.out / name}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
