#!/usr/bin/env bash
# The project's test command (README): every unit, property, integration, multi-process and
# fault-injection test on the virtual cell, the doc tests, then the hardware-in-loop tests on
# SocketCAN vcan0/vcan1 (directly where the kernel has CAN, else in a QEMU guest: tests/hil/).
set -euo pipefail
cd -- "$(dirname -- "${BASH_SOURCE[0]}")/.."

# Multi-process tests start the cell's binaries from the target directory.
cargo build --workspace --bins
if cargo nextest --version >/dev/null 2>&1; then
    # The HIL binary runs below, inside its guest.
    cargo nextest run --workspace --no-fail-fast -E 'not binary(hil)'
else
    echo "tests: cargo-nextest not found, using cargo test" >&2
    cargo test --workspace --no-fail-fast
fi
cargo test --workspace --doc
bash tests/hil/run.sh
