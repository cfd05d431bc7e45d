"""Real OpenGL (Mesa) reference renders for diffshade's parity tests.

Self-contained: depends only on numpy, PyOpenGL and ctypes (plus, for the
GLUT programs, a C compiler, freeglut and ``xvfb-run``). Import it as
``tests.gl.reference`` or load it by path.

Headless rendering goes through **OSMesa** (Mesa's off-screen library) or
**EGL** (a surfaceless Mesa display with an explicitly chosen 8-bit RGBA config,
drawing into framebuffer objects), whichever this machine has
(:func:`choose_platform`: OSMesa first; ``PYOPENGL_PLATFORM`` overrides, and
``DIFFSHADE_GL_HIDE=osmesa`` tests the EGL path where both exist). The choice is
made *before* this module imports ``OpenGL``: PyOpenGL fixes its platform when it is
first imported, so this module must be imported before anything else imports
``OpenGL`` in the process; :func:`gl_available` says so if it was not.

Public functions
----------------
``render_gl(scene, vertices, normals, triangles, *, float_output=False, alpha=False,
samples=0)``
    Draw a triangle list with per-vertex normals under ``scene`` (diffshade's
    JSON scene schema, as a dict) with the matching fixed-function calls.
    Returns ``(image, info)``: ``image`` is ``(H, W, 3)`` (``(H, W, 4)`` with
    ``alpha=True``), **row 0 at the top**, ``uint8`` framebuffer values (an
    8-bit RGBA buffer) or, with ``float_output=True``, ``float32`` values read
    from an RGBA32F framebuffer object. ``info`` holds ``GL_RENDERER``,
    ``GL_VERSION``, the backend and framebuffer used. ``samples=4`` draws into a
    4x multisample framebuffer object instead and resolves it (see
    :func:`render_gl`); ``info`` then also holds the sample count Mesa gave and
    its sample positions.
``render_glut_sphere_gl(scene, radius, slices, stacks, *, float_output=False,
alpha=False, samples=0, workdir=None)``
    The same, but drawing freeglut's own ``glutSolidSphere`` arrays and draw
    calls (captured from the real freeglut by ``glut_feedback.c``, then
    replayed with the same ``glDrawElements(GL_TRIANGLE_STRIP, ...)`` calls);
    see its docstring for why freeglut itself cannot draw into OSMesa.
``gl_available() -> (bool, reason)``
    Whether real Mesa rendering works in this process (for pytest skips).
``glut_available() -> (bool, reason)``
    Whether the GLUT programs can be built and run (cc, freeglut, xvfb-run).
``time_frames(scene, vertices, normals, triangles, n, *, float_output=False) -> float``
    Seconds per frame over ``n`` frames (glClear + draw + glFinish each).
``run_lecture(clicks, workdir) -> (frames, info)``
    Build and run ``lecture.c`` (the lecture's GLUT program) under ``xvfb-run``
    and return its frames, ``(500, 500, 3)`` ``uint8``, row 0 at the top.
``capture_glut_sphere(radius, slices, stacks, workdir) -> dict``
    Build and run ``glut_feedback.c``; the parsed capture (see
    :func:`load_glut_capture`).
``read_ppm(path) -> ndarray``
    A binary PPM (P6, maxval 255) as ``(H, W, 3)`` ``uint8``, rows as stored.

Scene conventions (diffshade's schema; every key optional, GL defaults)
------------------------------------------------------------------------
``viewport`` {width, height}; ``clear_color``; ``projection`` ``ortho`` /
``frustum`` (left right bottom top near far) or ``perspective`` (fovy aspect
near far, computed exactly as GLU 9's ``gluPerspective`` and loaded with
``glMultMatrixd``: libGLU would call into libGL, not into the OSMesa context);
``modelview`` row-major 4x4 (transposed for ``glLoadMatrixd``);
``shade_model`` ``smooth`` | ``flat`` (``phong`` raises ``ValueError``: it is
not a GL mode); ``specular_model`` must be ``blinn``; ``channels`` ``rgb`` |
``mono`` (every color's single number ``v`` becomes ``(v, v, v, 1)``; the
image is still RGB, compare one channel); ``clamp`` (``False`` turns off
``GL_CLAMP_VERTEX_COLOR``, ``GL_CLAMP_FRAGMENT_COLOR`` and
``GL_CLAMP_READ_COLOR``; an 8-bit buffer still clamps when it stores);
``normalize`` ``False`` | ``True`` (GL_NORMALIZE) | ``"rescale"``
(GL_RESCALE_NORMAL); ``light_model`` {ambient, local_viewer, two_side,
color_control}; ``lights``: entry ``i`` is ``GL_LIGHTi``, enabled, with its
position and spot direction set while the modelview is the identity (they are
eye coordinates; a 3-number position gets w = 1), omitted (or null)
diffuse/specular left at GL_LIGHTi's defaults, no ``lights`` key: no light on;
``material`` (``GL_FRONT_AND_BACK``, or ``GL_FRONT`` only when
``back_material`` is given, which then goes to ``GL_BACK``). Depth test
``GL_LESS``, depth cleared to 1. ``geometry`` is ignored (the mesh comes as
arrays). Triangles are drawn with ``glDrawElements(GL_TRIANGLES)`` in the
given order, so flat shading takes each triangle's *last* vertex
(``GL_LAST_VERTEX_CONVENTION``, checked at context creation). Vertex and
normal arrays are passed to GL as float32.
"""

from __future__ import annotations

import ctypes
import math
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

_OPENGL_PREIMPORTED = "OpenGL" in sys.modules


def _loadable(*names: str) -> str | None:
    """The first of the shared libraries ``names`` (ctypes names, e.g. ``OSMesa``) that
    loads here, or None."""
    import ctypes.util

    for name in names:
        path = ctypes.util.find_library(name)
        if path is None:
            continue
        try:
            ctypes.CDLL(path)
        except OSError:
            continue
        return path
    return None


def choose_platform() -> tuple[str, str]:
    """PyOpenGL's platform for headless Mesa, and why: ``PYOPENGL_PLATFORM`` if set;
    else OSMesa where libOSMesa loads, else EGL where Mesa's EGL vendor library loads
    (a surfaceless display). ``DIFFSHADE_GL_HIDE=osmesa`` (or ``egl``) hides one, to test
    the other where both are installed."""
    given = os.environ.get("PYOPENGL_PLATFORM")
    if given:
        return given, "PYOPENGL_PLATFORM"
    hidden = {x.strip().lower() for x in os.environ.get("DIFFSHADE_GL_HIDE", "").split(",")}
    found = []
    for platform, libs in (("osmesa", ("OSMesa",)), ("egl", ("EGL_mesa",))):
        if platform in hidden:
            found.append(f"{platform} hidden by DIFFSHADE_GL_HIDE")
            continue
        path = _loadable(*libs)
        if path is not None:
            return platform, f"{path} loads"
        found.append(f"no {platform} library ({', '.join('lib' + x for x in libs)})")
    return "osmesa", "; ".join(found)


if _OPENGL_PREIMPORTED:
    PLATFORM = (os.environ.get("PYOPENGL_PLATFORM", ""), "OpenGL was imported before")
else:
    PLATFORM = choose_platform()
    os.environ["PYOPENGL_PLATFORM"] = PLATFORM[0]

HERE = Path(__file__).resolve().parent
LECTURE_C = HERE / "lecture.c"
GLUT_FEEDBACK_C = HERE / "glut_feedback.c"
XVFB_ARGS = ["xvfb-run", "-a", "-s", "-screen 0 1024x768x24"]

#: Where float output goes under OSMesa: "fbo" (an RGBA32F framebuffer object) or
#: "osmesa" (OSMesa's own float RGBA buffer). EGL always uses the FBO.
FLOAT_TARGET = "fbo"

_GL: Any = None  # the OpenGL.GL module, once imported
_IMPORT_ERROR: str | None = None


def _import_gl() -> Any:
    global _GL, _IMPORT_ERROR
    if _GL is not None:
        return _GL
    if _IMPORT_ERROR is not None:
        raise RuntimeError(_IMPORT_ERROR)
    try:
        import OpenGL

        OpenGL.ERROR_CHECKING = True
        from OpenGL import GL
    except Exception as e:  # noqa: BLE001 - any import failure means "no GL here"
        _IMPORT_ERROR = f"cannot import PyOpenGL: {type(e).__name__}: {e}"
        raise RuntimeError(_IMPORT_ERROR) from e
    _GL = GL
    return GL


def _platform() -> str:
    from OpenGL import platform

    name = type(platform.PLATFORM).__name__.lower()
    if "osmesa" in name:
        return "osmesa"
    if "egl" in name:
        return "egl"
    return name


# ---------------------------------------------------------------------------- contexts


class _Context:
    """One GL context, made current on demand; the default framebuffer is an
    8-bit RGBA buffer (OSMesa) and float rendering uses an RGBA32F FBO."""

    def __init__(self) -> None:
        GL = _import_gl()
        self.backend = _platform()
        self.width = self.height = 0
        self._buf: Any = None
        self._fbos: dict[tuple[int, int, str], tuple[int, int, int]] = {}
        self._msaa_fbos: dict[tuple[int, int, str, int], tuple[int, int, int]] = {}
        self._probe = np.zeros((1, 1, 4), np.uint8)
        if self.backend == "osmesa":
            from OpenGL import osmesa

            self._osmesa = osmesa
            self.ctx = osmesa.OSMesaCreateContextExt(osmesa.OSMESA_RGBA, 24, 0, 0, None)
            if not self.ctx:
                raise RuntimeError("OSMesaCreateContextExt failed")
            if not osmesa.OSMesaMakeCurrent(self.ctx, self._probe, GL.GL_UNSIGNED_BYTE, 1, 1):
                raise RuntimeError("OSMesaMakeCurrent failed")
        elif self.backend == "egl":
            self._init_egl()
        else:
            raise RuntimeError(
                f"PyOpenGL platform is {self.backend!r}; this module needs osmesa or egl "
                "(set PYOPENGL_PLATFORM before anything imports OpenGL)"
            )
        self.renderer = GL.glGetString(GL.GL_RENDERER).decode()
        self.version = GL.glGetString(GL.GL_VERSION).decode()
        self.has_clamp_color = bool(GL.glClampColor)
        self.has_fbo = bool(GL.glGenFramebuffers)
        self.max_lights = int(GL.glGetIntegerv(GL.GL_MAX_LIGHTS))
        if int(GL.glGetIntegerv(GL.GL_PROVOKING_VERTEX)) != GL.GL_LAST_VERTEX_CONVENTION:
            raise RuntimeError("GL_PROVOKING_VERTEX is not GL_LAST_VERTEX_CONVENTION")

    # -- EGL (fallback backend) --
    def _init_egl(self) -> None:
        from OpenGL import EGL

        self._egl = EGL
        dpy = EGL.EGL_NO_DISPLAY
        try:
            get_platform_display = EGL.eglGetPlatformDisplayEXT
            dpy = get_platform_display(0x31DD, EGL.EGL_DEFAULT_DISPLAY, None)  # SURFACELESS_MESA
        except Exception:  # noqa: BLE001
            dpy = EGL.EGL_NO_DISPLAY
        if dpy == EGL.EGL_NO_DISPLAY:
            dpy = EGL.eglGetDisplay(EGL.EGL_DEFAULT_DISPLAY)
        major, minor = EGL.EGLint(), EGL.EGLint()
        if not EGL.eglInitialize(dpy, ctypes.pointer(major), ctypes.pointer(minor)):
            raise RuntimeError("eglInitialize failed")
        attribs = [
            EGL.EGL_RED_SIZE, 8, EGL.EGL_GREEN_SIZE, 8, EGL.EGL_BLUE_SIZE, 8,
            EGL.EGL_ALPHA_SIZE, 8, EGL.EGL_DEPTH_SIZE, 24,
            EGL.EGL_RENDERABLE_TYPE, EGL.EGL_OPENGL_BIT,
            EGL.EGL_SURFACE_TYPE, EGL.EGL_PBUFFER_BIT, EGL.EGL_NONE,
        ]  # fmt: skip
        attr = (EGL.EGLint * len(attribs))(*attribs)
        configs = (EGL.EGLConfig * 64)()
        n = EGL.EGLint()
        EGL.eglChooseConfig(dpy, attr, configs, 64, ctypes.pointer(n))
        chosen = None
        for k in range(n.value):  # the first match may be 10-bit: insist on exactly 8
            sizes = []
            for a in (EGL.EGL_RED_SIZE, EGL.EGL_GREEN_SIZE, EGL.EGL_BLUE_SIZE, EGL.EGL_ALPHA_SIZE):
                v = EGL.EGLint()
                EGL.eglGetConfigAttrib(dpy, configs[k], a, ctypes.pointer(v))
                sizes.append(v.value)
            if sizes == [8, 8, 8, 8]:
                chosen = configs[k]
                break
        if chosen is None:
            raise RuntimeError("no 8-bit RGBA EGL config")
        EGL.eglBindAPI(EGL.EGL_OPENGL_API)
        ctx = EGL.eglCreateContext(dpy, chosen, EGL.EGL_NO_CONTEXT, None)
        if ctx == EGL.EGL_NO_CONTEXT:
            raise RuntimeError("eglCreateContext failed")
        if not EGL.eglMakeCurrent(dpy, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, ctx):
            raise RuntimeError("eglMakeCurrent (surfaceless) failed")
        self.dpy, self.ctx = dpy, ctx

    def make_current(self, width: int, height: int, kind: str = "default", samples: int = 0) -> str:
        """Make the context current with a ``width`` x ``height`` target and return
        what it is: ``osmesa-rgba8`` (OSMesa's own 8-bit RGBA buffer),
        ``fbo-rgba8``, ``fbo-rgba32f`` or ``osmesa-float`` (OSMesa's float RGBA
        buffer, used for float output when ``FLOAT_TARGET == "osmesa"`` or the
        context has no framebuffer objects). ``kind``: ``default`` or ``float``.

        ``samples`` above 1: a multisample framebuffer object (``fbo-rgba8-msaa4``,
        ``fbo-rgba32f-msaa4``) is bound for drawing; :meth:`resolve` then blits it
        into the single-sample framebuffer object of the same format and binds that
        for reading."""
        GL = _GL
        has_fbo = getattr(self, "has_fbo", False)
        if samples > 1:
            if not has_fbo:
                raise RuntimeError(
                    "multisampling needs framebuffer objects, which this context lacks"
                )
            if self.backend == "osmesa":
                buf = self._buf
                if buf is None or buf.shape != (height, width, 4) or buf.dtype != np.uint8:
                    buf = self._buf = np.zeros((height, width, 4), np.uint8)
                if not self._osmesa.OSMesaMakeCurrent(
                    self.ctx, buf, GL.GL_UNSIGNED_BYTE, width, height
                ):
                    raise RuntimeError("OSMesaMakeCurrent failed")
                self.width, self.height = width, height
            else:
                self._egl.eglMakeCurrent(
                    self.dpy, self._egl.EGL_NO_SURFACE, self._egl.EGL_NO_SURFACE, self.ctx
                )
            fmt = "rgba32f" if kind == "float" else "rgba8"
            self._bind_fbo(width, height, fmt)  # the resolve target, made (and kept) first
            self._bind_msaa_fbo(width, height, fmt, samples)
            return f"fbo-{fmt}-msaa{samples}"
        if self.backend == "osmesa":
            float_buffer = kind == "float" and (FLOAT_TARGET == "osmesa" or not has_fbo)
            gltype = GL.GL_FLOAT if float_buffer else GL.GL_UNSIGNED_BYTE
            dtype = np.float32 if float_buffer else np.uint8
            buf = self._buf
            if buf is None or buf.shape != (height, width, 4) or buf.dtype != dtype:
                buf = self._buf = np.zeros((height, width, 4), dtype)
            if not self._osmesa.OSMesaMakeCurrent(self.ctx, buf, gltype, width, height):
                raise RuntimeError("OSMesaMakeCurrent failed")
            self.width, self.height = width, height
            if kind == "default" or float_buffer:
                if has_fbo:
                    GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, 0)
                return "osmesa-float" if float_buffer else "osmesa-rgba8"
        else:
            self._egl.eglMakeCurrent(
                self.dpy, self._egl.EGL_NO_SURFACE, self._egl.EGL_NO_SURFACE, self.ctx
            )
        if not has_fbo:
            raise RuntimeError("this context has no framebuffer objects")
        fmt = "rgba32f" if kind == "float" else "rgba8"
        self._bind_fbo(width, height, fmt)
        return f"fbo-{fmt}"

    def _bind_fbo(self, width: int, height: int, fmt: str) -> None:
        GL = _GL
        key = (width, height, fmt)
        if key not in self._fbos:
            fbo = int(GL.glGenFramebuffers(1))
            color, depth = (int(x) for x in GL.glGenRenderbuffers(2))
            GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fbo)
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, color)
            internal = GL.GL_RGBA32F if fmt == "rgba32f" else GL.GL_RGBA8
            GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, internal, width, height)
            GL.glFramebufferRenderbuffer(
                GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER, color
            )
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, depth)
            GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_DEPTH_COMPONENT24, width, height)
            GL.glFramebufferRenderbuffer(
                GL.GL_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER, depth
            )
            status = GL.glCheckFramebufferStatus(GL.GL_FRAMEBUFFER)
            if status != GL.GL_FRAMEBUFFER_COMPLETE:
                raise RuntimeError(f"framebuffer object incomplete (status 0x{int(status):x})")
            self._fbos[key] = (fbo, color, depth)
        fbo = self._fbos[key][0]
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fbo)
        GL.glDrawBuffer(GL.GL_COLOR_ATTACHMENT0)
        GL.glReadBuffer(GL.GL_COLOR_ATTACHMENT0)

    def _bind_msaa_fbo(self, width: int, height: int, fmt: str, samples: int) -> None:
        """Bind (making it once) a framebuffer object with ``samples``-sample color
        (``fmt``) and depth (24-bit) renderbuffers."""
        GL = _GL
        key = (width, height, fmt, samples)
        if key not in self._msaa_fbos:
            fbo = int(GL.glGenFramebuffers(1))
            color, depth = (int(x) for x in GL.glGenRenderbuffers(2))
            GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fbo)
            internal = GL.GL_RGBA32F if fmt == "rgba32f" else GL.GL_RGBA8
            for rb, form, attach in (
                (color, internal, GL.GL_COLOR_ATTACHMENT0),
                (depth, GL.GL_DEPTH_COMPONENT24, GL.GL_DEPTH_ATTACHMENT),
            ):
                GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, rb)
                GL.glRenderbufferStorageMultisample(
                    GL.GL_RENDERBUFFER, samples, form, width, height
                )
                got = int(
                    GL.glGetRenderbufferParameteriv(GL.GL_RENDERBUFFER, GL.GL_RENDERBUFFER_SAMPLES)
                )
                if got < samples:
                    raise RuntimeError(f"asked for {samples} samples, the renderbuffer has {got}")
                GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, attach, GL.GL_RENDERBUFFER, rb)
            status = GL.glCheckFramebufferStatus(GL.GL_FRAMEBUFFER)
            if status != GL.GL_FRAMEBUFFER_COMPLETE:
                raise RuntimeError(
                    f"multisample framebuffer object incomplete (status 0x{int(status):x})"
                )
            self._msaa_fbos[key] = (fbo, color, depth)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, self._msaa_fbos[key][0])
        GL.glDrawBuffer(GL.GL_COLOR_ATTACHMENT0)
        GL.glReadBuffer(GL.GL_COLOR_ATTACHMENT0)

    def sample_info(self) -> dict:
        """With a multisample framebuffer bound: ``GL_SAMPLES`` and the sample
        positions (``glGetMultisamplefv(GL_SAMPLE_POSITION, i)``: fractions of a pixel
        from its lower-left corner, GL's window y going up), ``None`` where this GL has
        no ``glGetMultisamplefv``."""
        GL = _GL
        n = int(GL.glGetIntegerv(GL.GL_SAMPLES))
        positions = None
        if bool(GL.glGetMultisamplefv):
            positions = []
            for i in range(n):
                val = np.zeros(2, np.float32)
                GL.glGetMultisamplefv(GL.GL_SAMPLE_POSITION, i, val)
                positions.append([float(val[0]), float(val[1])])
        return {"samples": n, "sample_positions": positions}

    def resolve(self, width: int, height: int, fmt: str, samples: int) -> None:
        """Blit (resolve: the mean of each pixel's samples) the multisample framebuffer
        object into the single-sample one of the same format, and bind that."""
        GL = _GL
        msaa = self._msaa_fbos[(width, height, fmt, samples)][0]
        single = self._fbos[(width, height, fmt)][0]
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, msaa)
        GL.glReadBuffer(GL.GL_COLOR_ATTACHMENT0)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, single)
        GL.glDrawBuffer(GL.GL_COLOR_ATTACHMENT0)
        GL.glBlitFramebuffer(
            0, 0, width, height, 0, 0, width, height, GL.GL_COLOR_BUFFER_BIT, GL.GL_NEAREST
        )
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, single)
        GL.glReadBuffer(GL.GL_COLOR_ATTACHMENT0)


_CONTEXT: _Context | None = None
_CONTEXT_ERROR: str | None = None


def _context() -> _Context:
    global _CONTEXT, _CONTEXT_ERROR
    if _CONTEXT is not None:
        return _CONTEXT
    if _CONTEXT_ERROR is not None:
        raise RuntimeError(_CONTEXT_ERROR)
    try:
        _CONTEXT = _Context()
    except Exception as e:  # noqa: BLE001
        _CONTEXT_ERROR = f"cannot create a Mesa GL context: {type(e).__name__}: {e}"
        raise RuntimeError(_CONTEXT_ERROR) from e
    return _CONTEXT


def gl_available() -> tuple[bool, str]:
    """``(True, "GL_RENDERER / GL_VERSION via backend")`` when real Mesa renders here
    (a 2x2 test frame is drawn and read back), else ``(False, reason)``."""
    if _OPENGL_PREIMPORTED and os.environ.get("PYOPENGL_PLATFORM") not in ("osmesa", "egl"):
        return False, (
            "OpenGL was imported before tests.gl.reference without PYOPENGL_PLATFORM=osmesa "
            "(or egl); import this module first or set the variable"
        )
    try:
        ctx = _context()
    except Exception as e:  # noqa: BLE001 - no library, no display, no context: not here
        return False, f"{e} (platform {PLATFORM[0]}: {PLATFORM[1]})"
    # With a context, everything else is this module's own code: a failure in it is a
    # bug to report, not a reason to skip.
    img, _ = render_gl(
        {"viewport": {"width": 2, "height": 2}, "clear_color": [0.25, 0.5, 1.0, 1.0]},
        np.zeros((0, 3)),
        np.zeros((0, 3)),
        np.zeros((0, 3), int),
    )
    if img[0, 0].tolist() != [64, 128, 255]:
        raise RuntimeError(f"test clear read back {img[0, 0].tolist()}, not [64, 128, 255]")
    return True, f"{ctx.renderer} / {ctx.version} via {ctx.backend}"


# ------------------------------------------------------------------------ scene state


def _color(v: Any, where: str) -> list[float]:
    """A GL color (4 floats): 1 number v -> (v, v, v, 1), 3 -> alpha 1, 4 as given."""
    a = np.atleast_1d(np.asarray(v, dtype=np.float64)).ravel()
    if a.size == 1:
        return [float(a[0])] * 3 + [1.0]
    if a.size == 3:
        return [*map(float, a), 1.0]
    if a.size == 4:
        return [*map(float, a)]
    raise ValueError(f"{where}: a color has 1, 3 or 4 numbers, got {a.size}")


def _vec(v: Any, n: int, where: str) -> list[float]:
    a = np.asarray(v, dtype=np.float64).ravel()
    if a.size != n:
        raise ValueError(f"{where}: expected {n} numbers, got {a.size}")
    return [*map(float, a)]


_LIGHT_KEYS = {
    "position", "ambient", "diffuse", "specular", "spot_direction", "spot_exponent",
    "spot_cutoff", "constant_attenuation", "linear_attenuation", "quadratic_attenuation",
}  # fmt: skip
_MATERIAL_KEYS = {"ambient", "diffuse", "specular", "emission", "shininess"}
_SCENE_KEYS = {
    "viewport", "clear_color", "projection", "modelview", "shade_model", "specular_model",
    "channels", "clamp", "normalize", "light_model", "lights", "material", "back_material",
    "geometry",
}  # fmt: skip


def _check(where: str, d: dict, allowed: set[str]) -> None:
    bad = set(d) - allowed
    if bad:
        raise ValueError(f"{where}: unknown keys {sorted(bad)}; allowed {sorted(allowed)}")


def _perspective_matrix(fovy: float, aspect: float, near: float, far: float) -> np.ndarray:
    """gluPerspective's matrix, row-major, computed as GLU 9.0 does (double)."""
    radians = fovy / 2 * math.pi / 180
    dz = far - near
    sine = math.sin(radians)
    if dz == 0 or sine == 0 or aspect == 0:
        raise ValueError("perspective: degenerate fovy/aspect/near/far")
    cot = math.cos(radians) / sine
    m = np.zeros((4, 4))
    m[0, 0] = cot / aspect
    m[1, 1] = cot
    m[2, 2] = -(far + near) / dz
    m[2, 3] = -2 * near * far / dz
    m[3, 2] = -1.0
    return m


def _reset_state(ctx: _Context) -> None:
    """Put everything this module touches back to GL's defaults (the context is reused)."""
    GL = _GL
    for k in range(ctx.max_lights):
        light = GL.GL_LIGHT0 + k
        GL.glDisable(light)
        on = [1.0, 1.0, 1.0, 1.0] if k == 0 else [0.0, 0.0, 0.0, 1.0]
        GL.glLightfv(light, GL.GL_AMBIENT, [0.0, 0.0, 0.0, 1.0])
        GL.glLightfv(light, GL.GL_DIFFUSE, on)
        GL.glLightfv(light, GL.GL_SPECULAR, on)
        GL.glMatrixMode(GL.GL_MODELVIEW)
        GL.glLoadIdentity()
        GL.glLightfv(light, GL.GL_POSITION, [0.0, 0.0, 1.0, 0.0])
        GL.glLightfv(light, GL.GL_SPOT_DIRECTION, [0.0, 0.0, -1.0])
        GL.glLightf(light, GL.GL_SPOT_EXPONENT, 0.0)
        GL.glLightf(light, GL.GL_SPOT_CUTOFF, 180.0)
        GL.glLightf(light, GL.GL_CONSTANT_ATTENUATION, 1.0)
        GL.glLightf(light, GL.GL_LINEAR_ATTENUATION, 0.0)
        GL.glLightf(light, GL.GL_QUADRATIC_ATTENUATION, 0.0)
    GL.glLightModelfv(GL.GL_LIGHT_MODEL_AMBIENT, [0.2, 0.2, 0.2, 1.0])
    GL.glLightModeli(GL.GL_LIGHT_MODEL_LOCAL_VIEWER, 0)
    GL.glLightModeli(GL.GL_LIGHT_MODEL_TWO_SIDE, 0)
    GL.glLightModeli(GL.GL_LIGHT_MODEL_COLOR_CONTROL, GL.GL_SINGLE_COLOR)
    _set_material(GL.GL_FRONT_AND_BACK, {}, "rgb")
    GL.glDisable(GL.GL_COLOR_MATERIAL)
    GL.glDisable(GL.GL_NORMALIZE)
    GL.glDisable(GL.GL_RESCALE_NORMAL)
    GL.glDisable(GL.GL_CULL_FACE)
    GL.glDisable(GL.GL_BLEND)
    GL.glDisable(GL.GL_DITHER)  # llvmpipe does not dither; make sure of it
    GL.glDisable(GL.GL_SCISSOR_TEST)
    GL.glDisable(GL.GL_TEXTURE_2D)
    GL.glFrontFace(GL.GL_CCW)
    GL.glPolygonMode(GL.GL_FRONT_AND_BACK, GL.GL_FILL)
    GL.glShadeModel(GL.GL_SMOOTH)
    GL.glEnable(GL.GL_DEPTH_TEST)
    GL.glDepthFunc(GL.GL_LESS)
    GL.glDepthMask(GL.GL_TRUE)
    GL.glDepthRange(0.0, 1.0)
    GL.glClearDepth(1.0)
    GL.glColorMask(GL.GL_TRUE, GL.GL_TRUE, GL.GL_TRUE, GL.GL_TRUE)
    GL.glColor4f(1.0, 1.0, 1.0, 1.0)
    if ctx.has_clamp_color:
        GL.glClampColor(GL.GL_CLAMP_VERTEX_COLOR, GL.GL_TRUE)
        GL.glClampColor(GL.GL_CLAMP_FRAGMENT_COLOR, GL.GL_FIXED_ONLY)
        GL.glClampColor(GL.GL_CLAMP_READ_COLOR, GL.GL_FIXED_ONLY)
    GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)


def _set_material(face: int, m: dict, channels: str) -> None:
    GL = _GL
    _check("material", m, _MATERIAL_KEYS)
    defaults = {
        "ambient": [0.2, 0.2, 0.2, 1.0],
        "diffuse": [0.8, 0.8, 0.8, 1.0],
        "specular": [0.0, 0.0, 0.0, 1.0],
        "emission": [0.0, 0.0, 0.0, 1.0],
    }
    names = {
        "ambient": GL.GL_AMBIENT,
        "diffuse": GL.GL_DIFFUSE,
        "specular": GL.GL_SPECULAR,
        "emission": GL.GL_EMISSION,
    }
    for key, pname in names.items():
        value = _color(m[key], f"material.{key}") if key in m else defaults[key]
        GL.glMaterialfv(face, pname, value)
    GL.glMaterialf(face, GL.GL_SHININESS, float(m.get("shininess", 0.0)))


def _setup_scene(
    ctx: _Context, scene: dict, float_output: bool, samples: int = 0
) -> tuple[int, int, str]:
    """Set all GL state for ``scene``; returns (width, height, framebuffer kind).
    ``samples`` above 1 binds a multisample framebuffer object with GL_MULTISAMPLE on
    (and per-sample shading off: one fragment color per pixel and primitive)."""
    GL = _GL
    _check("scene", scene, _SCENE_KEYS)
    vp = scene.get("viewport", {}) or {}
    width, height = int(vp.get("width", 500)), int(vp.get("height", 500))
    if width <= 0 or height <= 0:
        raise ValueError("viewport: width and height must be positive")
    shade = scene.get("shade_model", "smooth")
    if shade not in ("smooth", "flat"):
        raise ValueError(f"shade_model {shade!r} is not a GL mode (GL has smooth and flat)")
    if scene.get("specular_model", "blinn") != "blinn":
        raise ValueError("specular_model: GL's fixed-function lighting only does 'blinn'")
    channels = scene.get("channels", "rgb")
    if channels not in ("rgb", "mono"):
        raise ValueError(f"channels must be 'rgb' or 'mono', got {channels!r}")
    clamp = scene.get("clamp", True)
    normalize = scene.get("normalize", False)

    samples = _samples(samples)
    fb = ctx.make_current(width, height, "float" if float_output else "default", samples)
    _reset_state(ctx)
    if samples > 1:
        GL.glEnable(GL.GL_MULTISAMPLE)
        if bool(GL.glMinSampleShading):  # GL 4.0
            GL.glDisable(GL.GL_SAMPLE_SHADING)
        GL.glDisable(GL.GL_SAMPLE_ALPHA_TO_COVERAGE)
        GL.glDisable(GL.GL_SAMPLE_ALPHA_TO_ONE)
        GL.glDisable(GL.GL_SAMPLE_COVERAGE)

    GL.glViewport(0, 0, width, height)
    cc = _color(scene["clear_color"], "clear_color") if "clear_color" in scene else [0.0] * 4
    if np.size(scene.get("clear_color", 0.0)) == 1:
        cc[3] = 0.0  # a mono clear color keeps GL's default clear alpha, 0
    GL.glClearColor(*cc)

    # projection
    p = dict(scene.get("projection", {}) or {})
    kind = p.pop("type", "ortho")
    GL.glMatrixMode(GL.GL_PROJECTION)
    GL.glLoadIdentity()
    if kind in ("ortho", "frustum"):
        _check(f"projection ({kind})", p, {"left", "right", "bottom", "top", "near", "far"})
        d = {"left": -1.0, "right": 1.0, "bottom": -1.0, "top": 1.0, "near": -1.0, "far": 1.0}
        if kind == "frustum":
            d["near"] = 1.0
            d["far"] = 10.0
            missing = {"near", "far"} - set(p)
            if missing:
                raise ValueError(f"projection (frustum): give {sorted(missing)}")
        d.update({k: float(v) for k, v in p.items()})
        args = [d[k] for k in ("left", "right", "bottom", "top", "near", "far")]
        (GL.glOrtho if kind == "ortho" else GL.glFrustum)(*args)
    elif kind == "perspective":
        _check("projection (perspective)", p, {"fovy", "aspect", "near", "far"})
        m = _perspective_matrix(
            float(p["fovy"]),
            float(p.get("aspect", width / height)),
            float(p["near"]),
            float(p["far"]),
        )
        GL.glMultMatrixd(np.ascontiguousarray(m.T))
    else:
        raise ValueError(f"projection type {kind!r}: ortho, frustum or perspective")

    # lights, in eye coordinates: modelview is the identity while they are set
    GL.glMatrixMode(GL.GL_MODELVIEW)
    GL.glLoadIdentity()
    lights = list(scene.get("lights", None) or [])  # none: no light is enabled (GL's default)
    if len(lights) > ctx.max_lights:
        raise ValueError(f"{len(lights)} lights; GL_MAX_LIGHTS is {ctx.max_lights}")
    for i, light in enumerate(lights):
        _check(f"lights[{i}]", light, _LIGHT_KEYS)
        L = GL.GL_LIGHT0 + i
        w = f"lights[{i}]"
        if "position" in light:
            pos = np.asarray(light["position"], dtype=np.float64).ravel()
            if pos.size == 3:
                pos = np.append(pos, 1.0)
            GL.glLightfv(L, GL.GL_POSITION, _vec(pos, 4, f"{w}.position"))
        for key, pname in (
            ("ambient", GL.GL_AMBIENT),
            ("diffuse", GL.GL_DIFFUSE),
            ("specular", GL.GL_SPECULAR),
        ):
            if light.get(key) is not None:
                GL.glLightfv(L, pname, _color(light[key], f"{w}.{key}"))
        if "spot_direction" in light:
            GL.glLightfv(L, GL.GL_SPOT_DIRECTION, _vec(light["spot_direction"], 3, w))
        for key, pname in (
            ("spot_exponent", GL.GL_SPOT_EXPONENT),
            ("spot_cutoff", GL.GL_SPOT_CUTOFF),
            ("constant_attenuation", GL.GL_CONSTANT_ATTENUATION),
            ("linear_attenuation", GL.GL_LINEAR_ATTENUATION),
            ("quadratic_attenuation", GL.GL_QUADRATIC_ATTENUATION),
        ):
            if key in light:
                GL.glLightf(L, pname, float(light[key]))
        GL.glEnable(L)
    GL.glEnable(GL.GL_LIGHTING)

    lm = scene.get("light_model", {}) or {}
    _check("light_model", lm, {"ambient", "local_viewer", "two_side", "color_control"})
    if "ambient" in lm:
        GL.glLightModelfv(GL.GL_LIGHT_MODEL_AMBIENT, _color(lm["ambient"], "light_model.ambient"))
    GL.glLightModeli(GL.GL_LIGHT_MODEL_LOCAL_VIEWER, int(bool(lm.get("local_viewer", False))))
    GL.glLightModeli(GL.GL_LIGHT_MODEL_TWO_SIDE, int(bool(lm.get("two_side", False))))
    control = lm.get("color_control", "single_color")
    if control not in ("single_color", "separate_specular_color"):
        raise ValueError(f"light_model.color_control {control!r}")
    GL.glLightModeli(
        GL.GL_LIGHT_MODEL_COLOR_CONTROL,
        GL.GL_SEPARATE_SPECULAR_COLOR
        if control == "separate_specular_color"
        else GL.GL_SINGLE_COLOR,
    )

    back = scene.get("back_material")
    if back is None:
        _set_material(GL.GL_FRONT_AND_BACK, scene.get("material", {}) or {}, channels)
    else:
        _set_material(GL.GL_FRONT, scene.get("material", {}) or {}, channels)
        _set_material(GL.GL_BACK, back, channels)

    GL.glShadeModel(GL.GL_SMOOTH if shade == "smooth" else GL.GL_FLAT)
    if normalize == "rescale":
        GL.glEnable(GL.GL_RESCALE_NORMAL)
    elif normalize is True:
        GL.glEnable(GL.GL_NORMALIZE)
    elif normalize is not False:
        raise ValueError(f"normalize must be false, true or 'rescale', got {normalize!r}")

    if not clamp:
        if not ctx.has_clamp_color:
            raise RuntimeError("clamp false needs glClampColor, which this context lacks")
        GL.glClampColor(GL.GL_CLAMP_VERTEX_COLOR, GL.GL_FALSE)
        GL.glClampColor(GL.GL_CLAMP_FRAGMENT_COLOR, GL.GL_FALSE)
        GL.glClampColor(GL.GL_CLAMP_READ_COLOR, GL.GL_FALSE)
    elif float_output and ctx.has_clamp_color:
        # clamped colors in a float buffer: clamp the fragments too (GL_FIXED_ONLY would not)
        GL.glClampColor(GL.GL_CLAMP_FRAGMENT_COLOR, GL.GL_TRUE)

    mv = np.asarray(scene.get("modelview", np.eye(4)), dtype=np.float64)
    if mv.shape != (4, 4):
        raise ValueError(f"modelview must be 4x4, got shape {mv.shape}")
    GL.glLoadMatrixd(np.ascontiguousarray(mv.T))  # row-major in the scene, GL is column-major
    return width, height, fb


def _samples(samples: Any) -> int:
    n = int(samples)
    if n != samples or n < 0:
        raise ValueError(f"samples must be 0, 1 or a multisample count (4), got {samples!r}")
    return n


def _resolve_and_read(
    ctx: _Context, width: int, height: int, float_output: bool, alpha: bool, samples: int
) -> tuple[np.ndarray, dict]:
    """The image (resolving a multisample framebuffer first) and, for one, its
    sample count and positions."""
    extra: dict[str, Any] = {}
    if samples > 1:
        extra = ctx.sample_info()  # the multisample framebuffer object is still bound
        extra["samples_requested"] = samples
        ctx.resolve(width, height, "rgba32f" if float_output else "rgba8", samples)
    return _read(width, height, float_output, alpha), extra


def _read(width: int, height: int, float_output: bool, alpha: bool) -> np.ndarray:
    GL = _GL
    GL.glFinish()
    GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
    if float_output:
        data = GL.glReadPixels(0, 0, width, height, GL.GL_RGBA, GL.GL_FLOAT)
        img = np.frombuffer(np.asarray(data, dtype=np.float32).tobytes(), np.float32)
    else:
        data = GL.glReadPixels(0, 0, width, height, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE)
        raw = data if isinstance(data, bytes) else np.asarray(data, np.uint8).tobytes()
        img = np.frombuffer(raw, np.uint8)
    img = img.reshape(height, width, 4)[::-1]  # GL's row 0 is the bottom: flip to top-first
    return np.ascontiguousarray(img if alpha else img[..., :3])


def _arrays(vertices: Any, normals: Any, triangles: Any) -> tuple[np.ndarray, ...]:
    v = np.ascontiguousarray(np.asarray(vertices, dtype=np.float32).reshape(-1, 3))
    n = np.ascontiguousarray(np.asarray(normals, dtype=np.float32).reshape(-1, 3))
    t = np.ascontiguousarray(np.asarray(triangles).reshape(-1, 3).astype(np.uint32))
    if v.shape != n.shape:
        raise ValueError(f"vertices {v.shape} and normals {n.shape} differ in shape")
    if t.size and int(t.max()) >= len(v):
        raise ValueError("triangles index past the last vertex")
    return v, n, t


def _bind_arrays(v: np.ndarray, n: np.ndarray) -> None:
    GL = _GL
    GL.glEnableClientState(GL.GL_VERTEX_ARRAY)
    GL.glEnableClientState(GL.GL_NORMAL_ARRAY)
    GL.glVertexPointer(3, GL.GL_FLOAT, 0, v)
    GL.glNormalPointer(GL.GL_FLOAT, 0, n)


def _unbind_arrays() -> None:
    GL = _GL
    GL.glDisableClientState(GL.GL_VERTEX_ARRAY)
    GL.glDisableClientState(GL.GL_NORMAL_ARRAY)


def _info(ctx: _Context, fb: str) -> dict:
    return {
        "GL_RENDERER": ctx.renderer,
        "GL_VERSION": ctx.version,
        "backend": ctx.backend,
        "framebuffer": fb,
        "clamp_color": ctx.has_clamp_color,
    }


def render_gl(
    scene: dict,
    vertices: Any,
    normals: Any,
    triangles: Any,
    *,
    float_output: bool = False,
    alpha: bool = False,
    samples: int = 0,
) -> tuple[np.ndarray, dict]:
    """Render triangles ``(T, 3)`` (indices into ``vertices``/``normals``, ``(V, 3)``)
    with real Mesa under ``scene``. Returns ``(image, info)``, the image row 0 at the
    top: ``uint8`` ``(H, W, 3)`` from an 8-bit RGBA buffer, or ``float32`` from an
    RGBA32F buffer with ``float_output``; ``(H, W, 4)`` with ``alpha``.

    ``samples`` 0 or 1: a single-sample framebuffer, as above. ``samples=4``: OpenGL
    multisampling, drawn into a framebuffer object with 4-sample color (RGBA8, or
    RGBA32F with ``float_output``) and depth renderbuffers
    (``glRenderbufferStorageMultisample``) with GL_MULTISAMPLE on, then resolved by
    ``glBlitFramebuffer`` into a single-sample framebuffer object of the same format,
    which is read back. Each
    sample is covered and depth-tested on its own, but a primitive is shaded once per
    pixel (GL_SMOOTH colors interpolated at the pixel centre); the resolve is each
    pixel's mean over its samples. ``info`` then adds ``samples`` (``GL_SAMPLES`` of
    the multisample framebuffer; fewer than asked raises ``RuntimeError``),
    ``samples_requested`` and ``sample_positions`` (``[x, y]`` per sample, pixel
    fractions from the pixel's lower-left corner, y up as in GL's window; ``None``
    without ``glGetMultisamplefv``)."""
    ctx = _context()
    GL = _GL
    v, n, t = _arrays(vertices, normals, triangles)
    samples = _samples(samples)
    width, height, fb = _setup_scene(ctx, scene, float_output, samples)
    GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
    if t.size:
        _bind_arrays(v, n)
        GL.glDrawElements(GL.GL_TRIANGLES, t.size, GL.GL_UNSIGNED_INT, t)
        _unbind_arrays()
    image, extra = _resolve_and_read(ctx, width, height, float_output, alpha, samples)
    return image, _info(ctx, fb) | extra


def time_frames(
    scene: dict,
    vertices: Any,
    normals: Any,
    triangles: Any,
    n: int,
    *,
    float_output: bool = False,
    warmup: int = 3,
) -> float:
    """Seconds per frame: the state is set once, then ``n`` frames of glClear +
    glDrawElements + glFinish are timed (after ``warmup`` untimed frames, which
    absorb Mesa's shader compilation). No read-back is timed."""
    ctx = _context()
    GL = _GL
    v, nn, t = _arrays(vertices, normals, triangles)
    _setup_scene(ctx, scene, float_output)
    _bind_arrays(v, nn)
    mask = GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT
    try:
        for _ in range(warmup):
            GL.glClear(mask)
            GL.glDrawElements(GL.GL_TRIANGLES, t.size, GL.GL_UNSIGNED_INT, t)
            GL.glFinish()
        start = time.perf_counter()
        for _ in range(n):
            GL.glClear(mask)
            GL.glDrawElements(GL.GL_TRIANGLES, t.size, GL.GL_UNSIGNED_INT, t)
            GL.glFinish()
        return (time.perf_counter() - start) / max(n, 1)
    finally:
        _unbind_arrays()


# --------------------------------------------------------------------- GLUT programs


def glut_available() -> tuple[bool, str]:
    """Whether the GLUT programs (lecture.c, glut_feedback.c) can be built and run."""
    for tool in ("cc", "xvfb-run", "xauth"):
        if shutil.which(tool) is None:
            return False, f"{tool} not found (Debian: xvfb xauth freeglut3-dev gcc)"
    for header in ("/usr/include/GL/glut.h", "/usr/include/GL/freeglut_ext.h"):
        if not os.path.exists(header):
            return False, f"{header} missing (Debian: freeglut3-dev)"
    return True, "cc, freeglut and xvfb-run present"


def _build(src: Path, exe: Path, flags: list[str]) -> Path:
    if exe.exists() and exe.stat().st_mtime >= src.stat().st_mtime:
        return exe
    exe.parent.mkdir(parents=True, exist_ok=True)
    tmp = exe.with_name(exe.name + f".{os.getpid()}.tmp")
    cmd = ["cc", "-O2", "-o", str(tmp), str(src), *flags]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{r.stderr}")
    os.replace(tmp, exe)
    return exe


def _run_xvfb(args: list[str], cwd: Path, timeout: float = 120) -> str:
    cmd = [*XVFB_ARGS, *args]
    r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        raise RuntimeError(
            f"{' '.join(args)} under xvfb-run exited {r.returncode}:\n{r.stdout}\n{r.stderr}"
        )
    return r.stdout


def read_ppm(path: str | os.PathLike) -> np.ndarray:
    """A binary P6 PPM (maxval 255) as ``(H, W, 3)`` uint8, rows in file order."""
    data = Path(path).read_bytes()
    m = re.match(rb"P6\s+(?:#[^\n]*\s+)*(\d+)\s+(\d+)\s+(\d+)\s", data)
    if not m or int(m.group(3)) != 255:
        raise ValueError(f"{path}: not a P6 PPM with maxval 255")
    w, h = int(m.group(1)), int(m.group(2))
    pix = np.frombuffer(data, np.uint8, count=w * h * 3, offset=m.end())
    return pix.reshape(h, w, 3).copy()


def run_lecture(clicks: str, workdir: str | os.PathLike) -> tuple[list[np.ndarray], dict]:
    """Build ``lecture.c`` into ``workdir`` (if missing or older than the source),
    run it under ``xvfb-run -a`` with ``clicks`` (a string of L, M, R) and return
    ``(frames, info)``: frame 0 is the initial frame and frame k the one after
    click k, each ``(500, 500, 3)`` uint8, row 0 at the top. ``info`` has
    ``GL_RENDERER``, ``GL_VERSION`` and ``diffuse`` (the program's
    diffuseMaterial array at each frame, as printed by the program)."""
    if not re.fullmatch(r"[LMRlmr]*", clicks):
        raise ValueError(f"clicks must be a string of L, M and R, got {clicks!r}")
    workdir = Path(workdir)
    exe = _build(LECTURE_C, workdir / "lecture", ["-lglut", "-lGLU", "-lGL", "-lm"])
    prefix = workdir / f"lecture_{clicks or 'none'}"
    for old in workdir.glob(prefix.name + "_*.ppm"):
        old.unlink()
    out = _run_xvfb([str(exe), str(prefix), clicks], cwd=workdir)
    frames = [read_ppm(f"{prefix}_{k}.ppm") for k in range(len(clicks) + 1)]
    info: dict[str, Any] = {"diffuse": []}
    for line in out.splitlines():
        if line.startswith("GL_RENDERER: "):
            info["GL_RENDERER"] = line.split(": ", 1)[1]
        elif line.startswith("GL_VERSION: "):
            info["GL_VERSION"] = line.split(": ", 1)[1]
        elif line.startswith("frame "):
            parts = line.split()
            info["diffuse"].append([float(x) for x in parts[3:7]])
    return frames, info


def load_glut_capture(path: str | os.PathLike) -> dict:
    """Parse ``glut_feedback``'s text output into a dict: ``radius``, ``slices``,
    ``stacks``, ``GL_RENDERER``, ``GL_VERSION``, ``vertices`` and ``normals``
    (float32 ``(V, 3)``, exactly the arrays freeglut passed to glVertexPointer /
    glNormalPointer), ``draws`` (list of ``(mode_name, int64 index array)`` in
    call order), ``feedback_triangles`` (``(T, 3)`` vertex indices of the
    triangles GL assembled, in GL's order and vertex order), and the feedback
    check numbers ``feedback_max_position_error``, ``feedback_max_normal_error``,
    ``feedback_non_triangle_polygons``."""
    lines = Path(path).read_text().splitlines()
    out: dict[str, Any] = {}
    k = 0
    head = lines[k].split()
    out["radius"], out["slices"], out["stacks"] = float(head[1]), int(head[2]), int(head[3])
    k += 1
    out["GL_RENDERER"] = lines[k].split(" ", 1)[1]
    out["GL_VERSION"] = lines[k + 1].split(" ", 1)[1]
    k += 2
    nv = int(lines[k].split()[1])
    arr = np.array([[float(x) for x in lines[k + 1 + i].split()] for i in range(nv)], np.float64)
    arr = arr.reshape(nv, 6).astype(np.float32)
    out["vertices"], out["normals"] = arr[:, :3].copy(), arr[:, 3:].copy()
    k += 1 + nv
    nd = int(lines[k].split()[1])
    draws = []
    for i in range(nd):
        parts = lines[k + 1 + i].split()
        draws.append((parts[0], np.array([int(x) for x in parts[2:]], np.int64)))
    out["draws"] = draws
    k += 1 + nd
    nt = int(lines[k].split()[1])
    tris = [[int(x) for x in lines[k + 1 + i].split()[:3]] for i in range(nt)]
    out["feedback_triangles"] = np.array(tris, np.int64).reshape(nt, 3)
    k += 1 + nt
    for line in lines[k:]:
        parts = line.split()
        if parts and parts[0].startswith("feedback_"):
            out[parts[0]] = float(parts[1])
    return out


def capture_glut_sphere(
    radius: float, slices: int, stacks: int, workdir: str | os.PathLike, *, flat_frame: bool = False
) -> dict:
    """Build ``glut_feedback.c`` into ``workdir`` and capture what freeglut's
    ``glutSolidSphere(radius, slices, stacks)`` sends to GL (see
    :func:`load_glut_capture`). With ``flat_frame``, ``out["flat_frame"]`` is a real
    500x500 GL_FLAT frame of it in the lecture's scene (uint8, row 0 at the top)."""
    workdir = Path(workdir)
    flags = ["-rdynamic", "-lglut", "-lGL", "-ldl", "-lm"]
    exe = _build(GLUT_FEEDBACK_C, workdir / "glut_feedback", flags)
    tag = f"{radius!r}_{slices}_{stacks}".replace("/", "_")
    txt = workdir / f"glut_sphere_{tag}.txt"
    args = [str(exe), repr(float(radius)), str(slices), str(stacks), str(txt)]
    ppm = workdir / f"glut_sphere_{tag}_flat.ppm"
    if flat_frame:
        args.append(str(ppm))
    _run_xvfb(args, cwd=workdir)
    out = load_glut_capture(txt)
    if flat_frame:
        out["flat_frame"] = read_ppm(ppm)
    return out


_CAPTURES: dict[tuple[float, int, int], dict] = {}


def render_glut_sphere_gl(
    scene: dict,
    radius: float,
    slices: int,
    stacks: int,
    *,
    float_output: bool = False,
    alpha: bool = False,
    samples: int = 0,
    workdir: str | os.PathLike | None = None,
) -> tuple[np.ndarray, dict]:
    """Render freeglut's own ``glutSolidSphere(radius, slices, stacks)`` under
    ``scene``, like :func:`render_gl`.

    freeglut cannot draw into an OSMesa (or EGL) context: ``glutSolidSphere``
    exits unless ``glutInit`` ran (which needs an X display), reads
    ``fgStructure.CurrentWindow`` (NULL without a GLUT window: a crash), and calls
    libGL's dispatch, which is not the OSMesa context's. So the sphere is
    captured once from the real freeglut (``glut_feedback.c`` under ``xvfb-run``,
    cached per process and in ``workdir``, default a temporary folder) and its
    exact float32 arrays are replayed here with the same calls freeglut makes
    (client vertex/normal arrays, one ``glDrawElements(GL_TRIANGLE_STRIP)`` per
    stack). ``samples`` as for :func:`render_gl`."""
    samples = _samples(samples)
    key = (float(radius), int(slices), int(stacks))
    if key not in _CAPTURES:
        if workdir is None:
            import tempfile

            workdir = tempfile.mkdtemp(prefix="diffshade_gl_")
        _CAPTURES[key] = capture_glut_sphere(radius, slices, stacks, workdir)
    cap = _CAPTURES[key]
    ctx = _context()
    GL = _GL
    modes = {
        "TRIANGLE_STRIP": GL.GL_TRIANGLE_STRIP,
        "TRIANGLES": GL.GL_TRIANGLES,
        "TRIANGLE_FAN": GL.GL_TRIANGLE_FAN,
    }
    v, n = cap["vertices"], cap["normals"]
    width, height, fb = _setup_scene(ctx, scene, float_output, samples)
    GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
    _bind_arrays(v, n)
    for mode, idx in cap["draws"]:
        idx32 = np.ascontiguousarray(idx.astype(np.uint32))
        GL.glDrawElements(modes[mode], idx32.size, GL.GL_UNSIGNED_INT, idx32)
    _unbind_arrays()
    image, extra = _resolve_and_read(ctx, width, height, float_output, alpha, samples)
    info = _info(ctx, fb) | extra
    info["glut_capture"] = {k: cap[k] for k in ("GL_RENDERER", "GL_VERSION")}
    return image, info


__all__ = [
    "capture_glut_sphere",
    "gl_available",
    "glut_available",
    "load_glut_capture",
    "read_ppm",
    "render_gl",
    "render_glut_sphere_gl",
    "run_lecture",
    "time_frames",
]
