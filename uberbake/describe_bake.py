"""``uberbake inspect BAKE``: the paper's table for a finished bake.

Seyb et al. report, per level: lightmap texels, LLG probes, GLG probes, light
sets, doors, memory without and with the sets, bake time without and with them.
A bake layer records these in ``customLayerData['uberbake']['stats']``.
"""
from __future__ import annotations

import os


def is_bake_layer(path: str) -> bool:
    """True when ``path`` is a layer written by ``uberbake bake`` (cheap: reads metadata only)."""
    if not os.path.isfile(path):
        return False
    try:
        from pxr import Sdf

        layer = Sdf.Layer.FindOrOpen(path)
    except Exception:
        return False
    return layer is not None and "uberbake" in layer.customLayerData and \
        "stats" in layer.customLayerData["uberbake"]


def describe_bake(path: str) -> dict:
    """The bake's statistics and per-set storage as a plain dict (JSON keys in docs/cli.md)."""
    from pxr import Sdf

    layer = Sdf.Layer.FindOrOpen(path)
    info = dict(layer.customLayerData["uberbake"])
    out = {"bake": os.path.abspath(path), "stage": info.get("stage", ""), "encoding": info.get("encoding", ""),
           "inputHash": info.get("inputHash", ""), "raysTraced": int(info.get("raysTraced", 0)),
           "stats": dict(info.get("stats", {})), "sets": []}
    if info.get("sets"):
        sets = Sdf.Layer.FindOrOpen(os.path.join(os.path.dirname(os.path.abspath(path)), info["sets"]))
        root = sets.GetPrimAtPath("/LightSets") if sets else None
        for child in (root.nameChildren if root else []):
            if child.name == "Combinations":
                cs = child.attributes
                out["combinations"] = len(cs["uberbake:setOffsets"].default) - 1
                continue
            a = child.attributes
            row = {"path": a["uberbake:source"].default, "kind": a["uberbake:kind"].default,
                   "receivers": len(a["uberbake:receivers"].default),
                   "droppedEnergy": float(a["uberbake:droppedEnergy"].default)}
            if a.get("uberbake:llg:receivers") is not None:
                row["llgReceivers"] = len(a["uberbake:llg:receivers"].default)
                row["glgReceivers"] = len(a["uberbake:glg:receivers"].default)
                row["probeDroppedEnergy"] = float(a["uberbake:probes:droppedEnergy"].default)
            out["sets"].append(row)
    return out


def _mb(b) -> str:
    return f"{b / 1e6:.1f} MB"


def format_bake(d: dict) -> str:
    s = d["stats"]
    rows = [
        ("lightmap texels", f"{s.get('lightmapTexels', 0):,}"),
        ("LLG probes", f"{s.get('llgProbes', 0):,}"),
        ("GLG probes", f"{s.get('glgProbes', 0):,}"),
        ("light sets", f"{s.get('lightSets', 0)}"),
        ("doors", f"{s.get('doors', 0)}"),
        ("memory without sets", _mb(s.get("bytesWithoutSets", 0))),
        ("memory with sets", _mb(s.get("bytesWithSets", 0))),
        ("bake time without sets", f"{s.get('secondsWithoutSets', 0.0):.2f} s"),
        ("bake time with sets", f"{s.get('secondsWithSets', 0.0):.2f} s"),
    ]
    w = max(len(k) for k, _ in rows)
    lines = [f"bake {d['bake']} (of {d['stage']}, {d['encoding']})"]
    lines += [f"  {k:<{w}}  {v}" for k, v in rows]
    if d.get("sets"):
        lines.append(f"  {'combinations':<{w}}  {d.get('combinations', 0):,}")
        lines.append("  sets:")
        for x in d["sets"]:
            probes = "" if "llgReceivers" not in x else (
                f"; probes {x['llgReceivers']:,} LLG + {x['glgReceivers']:,} GLG, "
                f"{x['probeDroppedEnergy'] * 100:.2f}% dropped")
            lines.append(f"    {x['kind']:<9} {x['path']}: {x['receivers']:,} receivers, "
                         f"{x['droppedEnergy'] * 100:.2f}% energy dropped{probes}")
    return "\n".join(lines)
