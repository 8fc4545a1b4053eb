"""The fingerprint of the compiled kernel's C++ sources: setup.py builds it into the kernel
object, and `jshear.dem.kernel` compares it with the sources beside the package in a
source checkout, so that an object left by an older build is never used silently.

Standalone (no jshear or third-party import): setup.py loads this file by path, before
the package can be imported.
"""

from __future__ import annotations

import hashlib
import os

SUFFIXES = (".cc", ".h")


def source_hash(csrc: str) -> str:
    """The first 16 hex digits of the sha256 of the C++ sources in folder `csrc` (every
    .cc and .h file: its name and its bytes, in name order)."""
    digest = hashlib.sha256()
    for name in sorted(os.listdir(csrc)):
        if name.endswith(SUFFIXES):
            with open(os.path.join(csrc, name), "rb") as f:
                digest.update(name.encode() + b"\0" + f.read() + b"\0")
    return digest.hexdigest()[:16]
