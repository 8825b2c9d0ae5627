#!/usr/bin/env bash
# Installs what the test suite needs beyond a Rust toolchain (Debian/Ubuntu, as root).
# Every test that needs one of these skips with a message when it is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
for pkg in iproute2 nftables; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
if [ "${#need_apt[@]}" -gt 0 ]; then
  if [ "$(id -u)" -ne 0 ]; then
    echo "not root: cannot install ${need_apt[*]}; the tests that need them will skip" >&2
  else
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need_apt[@]}"
  fi
fi
