#!/usr/bin/env bash
# bf16 against f32 per network pass, as ratios within one process (the VM's speed drifts between
# launches): each launch of `examples/scaling N 3 bf16` runs f32 and bf16 alternately; the builds
# given alternate launch by launch. Prints, per build, the median f32 and bf16 totals and the
# median of the per-repeat bf16/f32 ratios.
# Usage: bash scripts/bf16_ratio.sh N THREADS ROUNDS BUILD... (e.g. target/release/examples/scaling)
set -euo pipefail
n=$1 threads=$2 rounds=$3
shift 3
out=$(mktemp)
for _ in $(seq "$rounds"); do
    for build in "$@"; do
        RAYON_NUM_THREADS=$threads "$build" "$n" 3 bf16 2>&1 | awk -v b="$build" '
            /^N = M/ && /total/ { match($0, /total [0-9.]+/); f = substr($0, RSTART + 6, RLENGTH - 6) }
            /bf16 \(/ { match($0, /total [0-9.]+/); g = substr($0, RSTART + 6, RLENGTH - 6); print b, f, g, g / f }'
    done
done >"$out"
python3 - "$out" <<'PY'
import collections, statistics as st, sys
runs = collections.defaultdict(list)
for line in open(sys.argv[1]):
    build, f, g, r = line.split()
    runs[build].append((float(f), float(g), float(r)))
for build, v in runs.items():
    print(f"{build}: {len(v)} repeats, f32 median {st.median(x[0] for x in v):.3f} s, "
          f"bf16 median {st.median(x[1] for x in v):.3f} s, bf16/f32 per repeat: median "
          f"{st.median(x[2] for x in v):.3f} (range {min(x[2] for x in v):.2f}-{max(x[2] for x in v):.2f})")
PY
rm -f "$out"
