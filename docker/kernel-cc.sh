#!/bin/sh
# The runtime image's stand-in for the C compiler (CC points here; no compiler is installed).
# rndf.native asks "$CC --version" to find its cached kernel build (see docker/prebuild_kernel.py):
# this prints the builder stage's compiler version, so the build made there is found. Asked to
# compile (a CPU other than the builder's: another cache key), it refuses, and rndf falls back to
# the torch fast path, which the server logs at model load.
if [ "$1" = "--version" ]; then
  exec cat /opt/rndf/cc-version.txt
fi
echo "kernel-cc: this image has no C compiler; its kernel was built for the build machine's CPU" \
  "(docker/README.md: rebuild the image on this CPU model)" >&2
exit 1
