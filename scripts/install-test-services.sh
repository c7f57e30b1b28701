#!/usr/bin/env bash
# The real services the tests start on loopback, from the package registries:
# - moto's S3-protocol server (PyPI), for the shared result cache (`--cache s3://...`);
# - qemu's user-mode emulator (Debian's qemu-user), which runs the binary as older and
#   newer x86-64 CPUs would, for the test that every level computes the same bits.
# Without them `cargo test --release` skips those tests with a message; CI installs
# them and sets WHEELRAIL_REQUIRE_SERVICES=1, so that there a missing one fails.
set -euo pipefail
if ! command -v moto_server >/dev/null 2>&1; then
  python3 -m pip install --quiet --disable-pip-version-check "moto[server]"
fi
moto_server --help >/dev/null
if ! command -v qemu-x86_64 >/dev/null 2>&1; then
  # the package lists of a fresh machine may be missing or old: update, then retry
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q qemu-user >/dev/null ||
    { apt-get update -q >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -q qemu-user >/dev/null; }
fi
qemu-x86_64 -version | head -1
echo "test services: moto_server $(python3 -c 'import moto; print(moto.__version__)')"
