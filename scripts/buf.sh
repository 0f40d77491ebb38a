#!/usr/bin/env bash
# Lint the wire contract with buf and check it for breaking changes against main.
# buf comes from the npm registry (pinned); without npx this says so and skips.
set -euo pipefail
cd "$(dirname "$0")/.."
BUF_VERSION=1.76.0
if ! command -v npx >/dev/null 2>&1; then
  echo "buf: npx not found (install Node.js to lint the proto contract); skipped" >&2
  exit 0
fi
buf() { npx --yes "@bufbuild/buf@${BUF_VERSION}" "$@"; }
buf lint
echo "buf lint: clean"
if git rev-parse --verify -q main >/dev/null; then
  buf breaking --against '.git#branch=main'
  echo "buf breaking: no breaking change against main"
else
  echo "buf breaking: no local main branch to compare against; skipped" >&2
fi
