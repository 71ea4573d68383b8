"""Build GL programs from the named GLSL files of ``runtime_glsl/``.

Sources are plain ``.glsl`` files loaded by name (`uberbake.runtime_glsl.load`).
They carry no ``#version``: `build_source` writes ``#version``, then one
``#define`` per variant option, then the file, and expands ``#include "x.glsl"``
lines (each file at most once per shader). After every piece of injected text
it writes a ``#line`` directive, so driver messages can be traced back.

Line numbering: file number ``i`` of a shader (0 = the main file, 1, 2 ...
for includes in order of first inclusion) is compiled with line numbers
``i * LINE_STRIDE + line`` and source-string number ``i``. The main file's
lines are therefore the driver's own line numbers, and `GLSLError` rewrites
every ``S:L(C)`` / ``S(L)`` / ``ERROR: S:L:`` location of a driver log to
``file.glsl:line:col`` even for drivers that ignore the source-string number
(Mesa reports 0 for every string).

``moderngl`` is imported inside functions: importing this module is free.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

from uberbake.errors import RuntimeContextError, UberBakeError

__all__ = ["LINE_STRIDE", "GLSL_VERSION", "GLSLError", "ShaderSource", "build_source", "rewrite_log",
           "create_context", "program", "compute_shader"]

#: Line-number offset between the files of one shader (a file must be shorter).
LINE_STRIDE = 10000
#: GLSL version written at the top of every shader.
GLSL_VERSION = "430 core"

_INCLUDE = re.compile(r'^\s*#\s*include\s+"([^"]+)"\s*$')
_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
# Driver log locations: Mesa "0:12(5): error", NVIDIA "0(12) : error", AMD/Intel "ERROR: 0:12: ".
_LOC_MESA = re.compile(r"(?m)^(\d+):(\d+)\((\d+)\)")
_LOC_NV = re.compile(r"(?m)^(\d+)\((\d+)\)")
_LOC_ERR = re.compile(r"(?m)^((?:ERROR|WARNING): )(\d+):(\d+):")


class GLSLError(UberBakeError):
    """A shader of ``runtime_glsl/`` failed to load, compile or link.

    The message is the driver log with its locations rewritten to
    ``file.glsl:line:col``; ``file`` is the first file it names.
    """


@dataclass(frozen=True)
class ShaderSource:
    """text : the full shader text; files : file name of each file number (0 = main)."""

    text: str
    files: tuple

    def location(self, line: int) -> tuple[str, int]:
        """(file name, line in that file) of a compiled line number."""
        i, ln = divmod(int(line), LINE_STRIDE)
        name = self.files[i] if 0 <= i < len(self.files) else f"<source {i}>"
        return name, ln


def _load(name: str) -> str:
    from uberbake import runtime_glsl

    try:
        return runtime_glsl.load(name)
    except (FileNotFoundError, IsADirectoryError, OSError) as e:
        raise GLSLError(f"no such GLSL file in runtime_glsl/ ({type(e).__name__})", file=name) from None


def _define_line(key: str, value) -> str:
    if not _IDENT.match(str(key)):
        raise GLSLError(f"bad #define name {key!r}")
    if value is None or value is True:
        return f"#define {key}"
    if value is False:
        return f"#define {key} 0"
    text = str(value)
    if "\n" in text:
        raise GLSLError(f"#define {key}: value must be one line")
    return f"#define {key} {text}"


def build_source(name: str, defines: dict | None = None, *, version: str = GLSL_VERSION) -> ShaderSource:
    """Full text of shader ``name`` with ``#version``, ``defines`` and includes expanded.

    Parameters
    ----------
    name : str
        File name in ``runtime_glsl/`` (e.g. ``"preview.frag.glsl"``).
    defines : dict name -> value or None
        One ``#define NAME VALUE`` each (None or True: ``#define NAME``).
    version : str
        ``#version`` line (default ``"430 core"``).

    Returns
    -------
    ShaderSource
    """
    files: list[str] = []
    out: list[str] = [f"#version {version}"]
    out += [_define_line(k, v) for k, v in (defines or {}).items()]

    def emit(fname: str, stack: tuple) -> None:
        if fname in stack:
            raise GLSLError("circular #include: " + " -> ".join(stack + (fname,)), file=fname)
        if fname in files:                      # include once
            return
        fid = len(files)
        files.append(fname)
        lines = _load(fname).splitlines()
        if len(lines) >= LINE_STRIDE:
            raise GLSLError(f"file longer than {LINE_STRIDE - 1} lines", file=fname)
        out.append(f"#line {fid * LINE_STRIDE + 1} {fid}")
        for k, line in enumerate(lines, start=1):
            m = _INCLUDE.match(line)
            if m:
                out.append(f"// included: {m.group(1)}")
                emit(m.group(1), stack + (fname,))
                out.append(f"#line {fid * LINE_STRIDE + k + 1} {fid}")
            else:
                if line.lstrip().startswith("#version"):
                    raise GLSLError(f"line {k}: #version is written by the loader; remove it", file=fname)
                out.append(line)

    emit(name, ())
    return ShaderSource("\n".join(out) + "\n", tuple(files))


def rewrite_log(log: str, source: ShaderSource) -> tuple[str, str | None]:
    """Rewrite the driver-log locations of one shader to ``file.glsl:line[:col]``.

    Returns (text, name of the first file named, or None).
    """
    first: list[str] = []

    def fmt(line, col=None):
        fname, ln = source.location(line)
        first.append(fname)
        return f"{fname}:{ln}" + (f":{col}" if col is not None else "")

    text = _LOC_MESA.sub(lambda m: fmt(int(m.group(2)), m.group(3)), log)
    text = _LOC_NV.sub(lambda m: fmt(int(m.group(2))), text)
    text = _LOC_ERR.sub(lambda m: m.group(1) + fmt(int(m.group(3))) + ":", text)
    return text, (first[0] if first else None)


def _raise_from(e: Exception, stages: dict) -> None:
    log = str(e)
    # Map each stage's log section to its own source.
    pieces = re.split(r"(?m)^(\w+_shader)\n=+\n", log)
    if len(pieces) > 1:
        out = [pieces[0]]
        first = None
        for title, body in zip(pieces[1::2], pieces[2::2]):
            s = stages.get(title)
            if s is not None:
                body, f = rewrite_log(body, s)
                first = first or f
            out.append(f"{title}\n{'=' * len(title)}\n{body}")
        text = "".join(out)
    else:
        s = next(iter(stages.values()))
        text, first = rewrite_log(log, s)
    names = ", ".join(s.files[0] for s in stages.values())
    raise GLSLError(f"GLSL build of {names} failed:\n{text.strip()}", file=first) from None


def create_context(require: int = 430):
    """A headless moderngl context (EGL) of at least GL ``require`` (430: compute shaders).

    Raises `uberbake.errors.RuntimeContextError` with the driver's reason when none exists.
    """
    try:
        import moderngl
    except ImportError as e:
        raise RuntimeContextError(f"moderngl is not installed ({e})") from None
    errors = []
    for backend in ("egl", None):
        try:
            if backend is None:
                return moderngl.create_standalone_context(require=require)
            return moderngl.create_standalone_context(backend=backend, require=require)
        except Exception as e:  # moderngl / glcontext raise plain Exceptions
            errors.append(f"{backend or 'default'}: {str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__}")
    raise RuntimeContextError(f"no OpenGL {require // 100}.{require % 100 // 10} context: " + "; ".join(errors))


def program(ctx, vertex: str, fragment: str, *, geometry: str | None = None,
            defines: dict | None = None, varyings: tuple = ()):
    """Compile and link a moderngl Program from named files with shared ``defines``.

    Raises `GLSLError` naming the file and line of each driver message.
    """
    import moderngl

    stages = {"vertex_shader": build_source(vertex, defines),
              "fragment_shader": build_source(fragment, defines)}
    if geometry:
        stages["geometry_shader"] = build_source(geometry, defines)
    try:
        return ctx.program(**{k: s.text for k, s in stages.items()}, varyings=varyings)
    except moderngl.Error as e:
        _raise_from(e, stages)


def compute_shader(ctx, name: str, defines: dict | None = None):
    """Compile a moderngl ComputeShader from ``runtime_glsl/<name>`` with ``defines``.

    Raises `GLSLError` naming the file and line of each driver message.
    """
    import moderngl

    src = build_source(name, defines)
    try:
        return ctx.compute_shader(src.text)
    except moderngl.Error as e:
        _raise_from(e, {"compute_shader": src})
