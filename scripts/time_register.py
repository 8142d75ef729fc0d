"""Whole-process time of `pcam register` per pair (what a user waits for: start, model load,
reading both clouds, registration, writing the record), per set, from a pairs TSV as
`scripts/check_pairs.py` and `scripts/fpfh_pairs.py --write-tsv` write it (set, name, source path,
target path, 16 values; no header).

    python scripts/time_register.py PAIRS.tsv [PAIRS.tsv ...] [--pcam target/release/pcam]
                                    [--label NAME] [--out times.tsv] [-- EXTRA PCAM ARGS]

One TSV row per pair: label, list (the pairs file's absolute path), set, name, seconds, exit code,
stopped_early, hypotheses (from the record's `search`). The medians per set go to stderr. Runs
the pairs in file order, one at a time, with the threads the command picks.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = []
    if "--" in argv:
        cut = argv.index("--")
        argv, extra = argv[:cut], argv[cut + 1:]
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("pairs", nargs="+")
    ap.add_argument("--pcam", default=os.path.join(ROOT, "target", "release", "pcam"))
    ap.add_argument("--label", default="pcam")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    out = open(args.out, "w") if args.out else sys.stdout
    out.write("label\tlist\tset\tname\tseconds\texit\tstopped_early\thypotheses\n")
    by_set = {}
    with tempfile.TemporaryDirectory() as tmp:
        record = os.path.join(tmp, "T.json")
        for path in args.pairs:
            for line in open(path):
                f = line.rstrip("\n").split("\t")
                if len(f) < 4:
                    continue
                cmd = [args.pcam, "register", f[2], f[3], "-o", record, "--quiet", *extra]
                t0 = time.perf_counter()
                rc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).returncode
                secs = time.perf_counter() - t0
                early, hyps = "", ""
                if rc == 0:
                    search = json.load(open(record)).get("search") or {}
                    early, hyps = str(search.get("stopped_early", "")), str(search.get("hypotheses", ""))
                out.write(f"{args.label}\t{os.path.abspath(path)}\t{f[0]}\t{f[1]}\t{secs:.4f}\t{rc}\t{early}\t{hyps}\n")
                out.flush()
                by_set.setdefault(f[0], []).append(secs)
    for s, times in by_set.items():
        print(f"{args.label} {s}: {len(times)} pairs, median {statistics.median(times):.2f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
