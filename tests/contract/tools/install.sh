#!/usr/bin/env bash
# The contract tests' third-party tools, installed idempotently (the tests' fixtures run this when a tool is missing):
#   grpcurl  built from the Go module proxy into .cache/bin (gitignored), pinned to GRPCURL_VERSION
#   buf      the npm package @bufbuild/buf, from tests/contract/tools/package-lock.json (node_modules gitignored)
# Usage: tests/contract/tools/install.sh [grpcurl] [buf]   (no argument: both)
# Exit 3: a toolchain is missing (go, or node/npm); the tests that need it skip and say which.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)"
TOOLS="$ROOT/tests/contract/tools"
GRPCURL_VERSION=v1.9.1

install_grpcurl() {
  local bin="$ROOT/.cache/bin/grpcurl" stamp="$ROOT/.cache/bin/grpcurl.version"
  if [ -x "$bin" ] && [ "$(cat "$stamp" 2>/dev/null)" = "$GRPCURL_VERSION" ]; then return 0; fi
  local go
  go="$(command -v go || true)"
  [ -n "$go" ] || go=/usr/local/go/bin/go
  if [ ! -x "$go" ]; then echo "go is not installed: it is needed to build grpcurl (apt-get install golang-go)" >&2; exit 3; fi
  mkdir -p "$ROOT/.cache/bin"
  echo "building grpcurl $GRPCURL_VERSION with $("$go" version) (the first build downloads its modules: minutes)" >&2
  GOBIN="$ROOT/.cache/bin" "$go" install "github.com/fullstorydev/grpcurl/cmd/grpcurl@$GRPCURL_VERSION"
  echo "$GRPCURL_VERSION" > "$stamp"
}

install_buf() {
  local stamp="$TOOLS/node_modules/.installed"
  if [ -x "$TOOLS/node_modules/.bin/buf" ] && [ "$stamp" -nt "$TOOLS/package-lock.json" ]; then return 0; fi
  if ! command -v npm >/dev/null; then echo "npm is not installed: it is needed for buf (apt-get install npm)" >&2; exit 3; fi
  npm ci --prefix "$TOOLS" --no-audit --no-fund >&2
  touch "$stamp"
}

[ $# -gt 0 ] || set -- grpcurl buf
for tool in "$@"; do
  case "$tool" in
    grpcurl) install_grpcurl ;;
    buf) install_buf ;;
    *) echo "unknown tool $tool (grpcurl, buf)" >&2; exit 2 ;;
  esac
done
