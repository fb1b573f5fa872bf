#!/bin/sh
# Synthetic city-block scans for the memory/throughput runs (BENCHMARKS.md):
#   tools/make_block.sh OUT.ply POINTS [SEED]      e.g. tools/make_block.sh /tmp/block10m.ply 10000000
set -eu
cd "$(dirname "$0")/.."
exec cargo run --release --quiet --example make_block -- "$@"
