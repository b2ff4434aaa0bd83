"""Pick a headless OpenGL backend for MuJoCo *before* mujoco is imported.

MuJoCo chooses its GL backend once, at import time, from ``MUJOCO_GL``. We honour a value the user
set; otherwise we use EGL when an EGL device can be initialised here and fall back to OSMesa when it
cannot (the probe is a few ctypes calls, no subprocess). Import this module before ``mujoco``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

_EGL_PLATFORM_DEVICE_EXT = 0x313F


def _egl_works() -> bool:
    """True when libEGL loads and its first device initialises (what mujoco.egl does)."""
    try:
        lib = ctypes.CDLL(ctypes.util.find_library("EGL") or "libEGL.so.1")
        getproc = lib.eglGetProcAddress
        getproc.restype = ctypes.c_void_p
        getproc.argtypes = [ctypes.c_char_p]
        q_ptr = getproc(b"eglQueryDevicesEXT")
        d_ptr = getproc(b"eglGetPlatformDisplayEXT")
        if not q_ptr or not d_ptr:
            return False
        query = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p),
                                 ctypes.POINTER(ctypes.c_int))(q_ptr)
        get_display = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p)(d_ptr)
        n = ctypes.c_int(0)
        devices = (ctypes.c_void_p * 8)()
        if not query(8, devices, ctypes.byref(n)) or n.value < 1:
            return False
        lib.eglInitialize.restype = ctypes.c_uint
        lib.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_int), ctypes.POINTER(ctypes.c_int)]
        lib.eglTerminate.argtypes = [ctypes.c_void_p]
        for i in range(n.value):
            dpy = get_display(_EGL_PLATFORM_DEVICE_EXT, devices[i], None)
            major, minor = ctypes.c_int(0), ctypes.c_int(0)
            if dpy and lib.eglInitialize(dpy, ctypes.byref(major), ctypes.byref(minor)):
                lib.eglTerminate(dpy)
                return True
        return False
    except (OSError, AttributeError, TypeError):
        return False


def setup_gl() -> str:
    """Set ``MUJOCO_GL`` (``egl``, else ``osmesa``) unless set or mujoco is already imported;
    return the backend in effect."""
    if "MUJOCO_GL" in os.environ or "mujoco" in sys.modules:
        return os.environ.get("MUJOCO_GL", "")
    backend = "egl" if _egl_works() else "osmesa"
    os.environ["MUJOCO_GL"] = backend
    if backend == "osmesa":
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    return backend


BACKEND = setup_gl()
