"""Import open3d on machines without a system libusb.

open3d's wheel links ``libusb-1.0.so.0``, which a fresh Debian/Ubuntu server lacks. The
``libusb-package`` wheel ships that library; loading it with RTLD_GLOBAL before the first
``import open3d`` satisfies the dynamic linker. Import open3d only through this module.
"""
from __future__ import annotations

import ctypes


def _preload_libusb() -> None:
    try:
        import libusb_package
    except ImportError:  # system libusb may exist; let open3d's own import report otherwise
        return
    path = libusb_package.get_library_path()
    if path is not None:
        ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)


_preload_libusb()
import open3d  # noqa: E402

o3d = open3d
__all__ = ["o3d"]
