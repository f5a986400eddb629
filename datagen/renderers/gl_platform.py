"""The offscreen OpenGL platform (EGL or OSMesa), chosen once per process before anything imports
OpenGL: PyOpenGL binds to ``$PYOPENGL_PLATFORM`` on first import and cannot switch afterwards.

``egl`` (default, with ``EGL_PLATFORM=surfaceless``) or ``osmesa`` (the fallback for machines
without EGL). OSMesa needs libOSMesa (Debian: libosmesa6) and PyOpenGL >= 3.1.10, while pyrender
pins 3.1.0 (whose OSMesa binding fails): ``./dev.sh setup`` installs 3.1.10 on its own into
``.venv/gl-osmesa`` (:data:`OSMESA_PYOPENGL_DIR`), which :func:`select_platform` puts first on
``sys.path`` when osmesa is chosen, so the EGL path keeps pyrender's pin. Both give the same
bytes (measured: identical depth, instance ids and RGB on IC-BIN frames).

The choice travels in the environment, so spawned worker processes inherit it. Importing this
module imports no OpenGL.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

PLATFORMS = ("egl", "osmesa")
OSMESA_PYOPENGL_DIR = Path(sys.prefix) / "gl-osmesa"     # PyOpenGL >= 3.1.10 for OSMesa, see above
OSMESA_MIN_PYOPENGL = (3, 1, 10)


def select_platform(platform: str | None = None) -> str:
    """Choose the PyOpenGL platform before pyrender is imported: the option, else
    $PYOPENGL_PLATFORM, else egl (with EGL_PLATFORM=surfaceless unless set)."""
    current = os.environ.get("PYOPENGL_PLATFORM")
    if platform is not None:
        if platform not in PLATFORMS:
            raise ValueError(f"unknown platform {platform!r}; choose from {', '.join(PLATFORMS)}")
        if current != platform and "OpenGL.platform" in sys.modules:
            raise RuntimeError(f"PyOpenGL is already initialised for PYOPENGL_PLATFORM={current!r} in this "
                               f"process; cannot switch to {platform!r} (set it before anything imports OpenGL)")
        os.environ["PYOPENGL_PLATFORM"] = platform
    else:
        platform = os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        if platform not in PLATFORMS:
            raise ValueError(f"PYOPENGL_PLATFORM={platform!r} is not supported; use one of {', '.join(PLATFORMS)}")
    if platform == "egl":
        os.environ.setdefault("EGL_PLATFORM", "surfaceless")
    elif "OpenGL" not in sys.modules:
        _use_osmesa_pyopengl()
    return platform


def _pyopengl_version() -> tuple[int, ...]:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return tuple(int(x) for x in version("PyOpenGL").split(".")[:3] if x.isdigit())
    except PackageNotFoundError:
        return ()


def _use_osmesa_pyopengl() -> None:
    """Make ``import OpenGL`` find a PyOpenGL that works with OSMesa, or fail with the fix."""
    import ctypes.util
    if ctypes.util.find_library("OSMesa") is None:
        raise RuntimeError("PYOPENGL_PLATFORM=osmesa needs the OSMesa library (Debian/Ubuntu: apt install "
                           "libosmesa6; ./dev.sh setup installs it)")
    if _pyopengl_version() >= OSMESA_MIN_PYOPENGL:
        return
    if (OSMESA_PYOPENGL_DIR / "OpenGL").is_dir():
        sys.path.insert(0, str(OSMESA_PYOPENGL_DIR))
        os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(OSMESA_PYOPENGL_DIR), os.environ.get("PYTHONPATH")]))
        if _pyopengl_version() >= OSMESA_MIN_PYOPENGL:
            return
    raise RuntimeError(f"PYOPENGL_PLATFORM=osmesa needs PyOpenGL >= 3.1.10 (pyrender pins 3.1.0, whose OSMesa "
                       f"binding fails): ./dev.sh setup installs it into {OSMESA_PYOPENGL_DIR}, or run "
                       f"pip install --no-deps --target {OSMESA_PYOPENGL_DIR} PyOpenGL==3.1.10")
