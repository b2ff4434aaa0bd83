"""Serve a robot policy to the StereoPatch Workbench over WebSocket + msgpack.

This package imports numpy, msgpack and websockets only (never ``stereopatch`` or ``workbench``), so
it installs into the policy framework's own environment: its Python, its torch, its GPU.
"""
__version__ = "0.1.0"
