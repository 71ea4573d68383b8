"""UberBake for USD: light baking with run-time switchable light sets and doors.

Importing the package registers the UberBake USD schema plugin. This must happen
before USD builds its schema registry (the first stage opened or the first
``Usd.SchemaRegistry()`` call); registering later "succeeds" but the schema stays
missing for the life of the process, so every entry point imports ``uberbake``
first. See docs/schemas.md.
"""
from __future__ import annotations

__version__ = "0.1.0"

_PLUGIN_REGISTERED = False


def plugin_dir() -> str:
    """Folder holding the UberBake plugInfo.json (top-level usd_plugins/ in the repo)."""
    try:
        from importlib.resources import files

        return str(files("uberbake.usd_plugins"))
    except ModuleNotFoundError:  # running from a source tree that is not installed
        import os

        return os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "usd_plugins")


def register_plugin() -> None:
    """Register the codeless schema plugin once per process (idempotent)."""
    global _PLUGIN_REGISTERED
    if _PLUGIN_REGISTERED:
        return
    from pxr import Plug

    reg = Plug.Registry()
    if reg.GetPluginWithName("uberbake") is None:
        reg.RegisterPlugins(plugin_dir())
    _PLUGIN_REGISTERED = True


register_plugin()
