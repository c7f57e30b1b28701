#!/usr/bin/env bash
# The real services the tests start on loopback, from the package registries:
# - moto's S3-protocol server (PyPI), for the shared result cache (`--cache s3://...`).
# Without them `cargo test --release` skips those tests with a message; CI installs
# them and sets WHEELRAIL_REQUIRE_SERVICES=1, so that there a missing one fails.
set -euo pipefail
if ! command -v moto_server >/dev/null 2>&1; then
  python3 -m pip install --quiet --disable-pip-version-check "moto[server]"
fi
moto_server --help >/dev/null
echo "test services: moto_server $(python3 -c 'import moto; print(moto.__version__)')"
