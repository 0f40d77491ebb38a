"""Compiles rndf's C kernel (rndf/csrc/rndf_forward.c) into the image's kernel cache at build
time, so that the runtime stage needs no compiler (docker/server.Dockerfile's builder stage).

rndf.native keys its cache by the kernel source, the compiler's ``--version`` text, the CPU's
flags and the compile flags, and asks the compiler for its version before it looks into the
cache. This script builds the library into $RNDF_NATIVE_CACHE and writes the compiler's
``--version`` text to VERSION_FILE (argv[1]); the runtime stage's ``cc`` (docker/kernel-cc.sh)
prints that text and compiles nothing, so the cached build is found on the same CPU model,
and on another CPU the key differs, the stand-in refuses to compile and the server falls
back to the torch fast path (rndf.fast logs which path each model uses).
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

from rndf.native import load_library

logger = logging.getLogger(__name__)


def main(argv: list[str]) -> int:
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    version_file = Path(argv[1])
    cc = shutil.which(os.environ.get("CC") or "cc")
    if cc is None:
        logger.error("no C compiler on PATH")
        return 1
    # the same call as rndf.native.build_library makes, so that the text (and the key) match
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30, check=True).stdout
    library = load_library()
    logger.info("kernel built: %s (vector width %d floats)", library._name, library.rndf_vector_width())
    version_file.parent.mkdir(parents=True, exist_ok=True)
    version_file.write_text(version)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
