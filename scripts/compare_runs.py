"""pcam (`examples/real_pairs` output) beside Open3D FPFH + RANSAC + ICP (`scripts/fpfh_pairs.py`
results) on the same pairs, per set.

    python scripts/compare_runs.py --fpfh fpfh-results.tsv PCAM_OUT[=LIST] [PCAM_OUT[=LIST] ...]
                                   [--markdown] [--by-run]

PCAM_OUT is the standard output of `target/release/examples/real_pairs SET` (its per-pair lines:
set, name, ok/FAIL, RE, TE, ..., reliable, seconds; and its `error` lines). Pairs are matched by
set and name (and, for a repeated name, by order). The check lists of `scripts/check_pairs.py`
share set and pair names (the train_real pairs are the same in every list), so say which FPFH rows
a run goes with: ``=real`` for the named sets (`real_pairs all`, `3dmatch`, ...) or ``=PATH`` for
`real_pairs tsv:PATH` (fpfh_pairs.py's `list` column holds the pairs file's absolute path). Without
``=LIST`` a run matches any FPFH row, and a name found in two lists is an error.

Per set: pairs; successes of pcam and of FPFH (each run's own verdict of success: real_pairs's
ok/FAIL, fpfh_pairs.py's success column, both at 15° / 0.3 m, bunny 5° / 1 cm); on the pairs both
got right, the median TE and RE of each and the ratio pcam / FPFH of those medians; the median
seconds per pair of each; and pcam's reliability verdict: wrong poses flagged (not reliable) of all
wrong poses, right poses flagged of all right ones (a pcam error counts as a wrong, flagged pose).
Rows are per set over all runs given (sets of different lists with one name, like
train_real_balm of two check lists, are kept apart by the list's name); ``--by-run`` prints one
table per run instead.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import statistics
import sys
from collections import OrderedDict
from typing import Dict, List, Optional, Tuple

PAIR_LINE = re.compile(
    r"^(?P<set>\S+)\s+(?P<name>.*?)\s+(?P<verdict>ok|FAIL)\s+RE\s+(?P<re>\S+)\s+TE\s+(?P<te>\S+)\s+"
    r"fitness\s.*?\sreliable\s+(?P<reliable>true|false)\s+(?P<secs>\S+) s(?:\s+\||\s*$)")
ERROR_LINE = re.compile(r"^(?P<set>\S+)\s+(?P<name>.*?)\s+error\s+(?P<error>.*)$")
SUMMARY_LINE = re.compile(
    r"^(?P<set>\S+): (?P<ok>\d+)/(?P<n>\d+) ok, median (?P<secs>\S+) s/pair; "
    r"wrong passed (?P<wp>\d+) / right flagged (?P<rf>\d+)\s*$")


def read_pcam(path: str) -> Tuple[str, List[Dict], Dict[str, Dict]]:
    """(first line: the CPU, per-pair records in order, the closing per-set summaries)."""
    lines = open(path, errors="replace").read().splitlines()
    cpu = lines[0] if lines else ""
    pairs, summaries = [], {}
    for line in lines:
        m = PAIR_LINE.match(line)
        if m:
            pairs.append(dict(set=m["set"], name=m["name"].strip(), ok=m["verdict"] == "ok",
                              re=float(m["re"]), te=float(m["te"]), reliable=m["reliable"] == "true",
                              secs=float(m["secs"]), error=None))
            continue
        m = SUMMARY_LINE.match(line)
        if m:
            summaries[m["set"]] = {k: (float(v) if k == "secs" else v if k == "set" else int(v))
                                   for k, v in m.groupdict().items()}
            continue
        m = ERROR_LINE.match(line)
        if m:
            pairs.append(dict(set=m["set"], name=m["name"].strip(), ok=False, re=math.nan, te=math.nan,
                              reliable=False, secs=math.nan, error=m["error"]))
    return cpu, pairs, summaries


def read_fpfh(paths: List[str]) -> List[Dict]:
    rows = []
    for path in paths:
        lines = open(path).read().splitlines()
        head = lines[0].split("\t")
        for l in lines[1:]:
            if not l.strip():
                continue
            r = dict(zip(head, l.split("\t")))
            rows.append(dict(list=r["list"], set=r["set"], name=r["name"], re=float(r["re_deg"]),
                             te=float(r["te"]), secs=float(r["seconds"]), ok=r["success"] == "1"))
    return rows


def keyed(records: List[Dict], with_list: bool) -> "OrderedDict[tuple, Dict]":
    """(list?, set, name, k): the k-th record of that set and name."""
    seen: Dict[tuple, int] = {}
    out: "OrderedDict[tuple, Dict]" = OrderedDict()
    for r in records:
        base = ((r["list"],) if with_list else ()) + (r["set"], r["name"])
        k = seen.get(base, 0)
        seen[base] = k + 1
        out[base + (k,)] = r
    return out


def median(xs: List[float]) -> float:
    xs = [x for x in xs if not math.isnan(x)]
    return statistics.median(xs) if xs else math.nan


def list_label(lst: Optional[str]) -> str:
    if not lst or lst == "real":
        return ""
    d = os.path.basename(os.path.dirname(lst))
    return d or os.path.basename(lst)


def match(run_path: str, lst: Optional[str], fpfh: List[Dict]):
    cpu, pcam, summaries = read_pcam(run_path)
    if lst is not None:
        want = lst if lst == "real" else os.path.abspath(lst)
        rows = [r for r in fpfh if r["list"] == want]
        if not rows:
            sys.exit(f"{run_path}: no FPFH row of list {want!r} (lists: {sorted({r['list'] for r in fpfh})})")
    else:
        rows = fpfh
        lists_of: Dict[tuple, set] = {}
        for r in rows:
            lists_of.setdefault((r["set"], r["name"]), set()).add(r["list"])
        for p in pcam:
            if len(lists_of.get((p["set"], p["name"]), ())) > 1:
                sys.exit(f"{run_path}: {p['set']} {p['name']} is in several FPFH lists "
                         f"({sorted(lists_of[(p['set'], p['name'])])}): give {run_path}=LIST")
    fk = keyed([dict(r, list="") for r in rows], False)
    pk = keyed(pcam, False)
    matched = [(pk[k], fk[k]) for k in pk if k in fk]
    only_pcam = [k for k in pk if k not in fk]
    only_fpfh = [k for k in fk if k not in pk and k[0] in {p["set"] for p in pcam}]
    for s, summ in summaries.items():  # cross-check the parse against real_pairs's own tally
        mine = [p for p in pcam if p["set"] == s]
        if len(mine) != summ["n"] or sum(p["ok"] for p in mine) != summ["ok"]:
            print(f"warning: {run_path}: set {s}: parsed {sum(p['ok'] for p in mine)}/{len(mine)} ok, "
                  f"real_pairs says {summ['ok']}/{summ['n']}", file=sys.stderr)
    return cpu, matched, only_pcam, only_fpfh


def set_row(label: str, pairs: List[Tuple[Dict, Dict]], errors: bool = True) -> Dict:
    """One row; ``errors`` False leaves out the TE / RE medians (the all-sets row mixes units)."""
    both = [(p, f) for p, f in pairs if p["ok"] and f["ok"]]
    wrong = [p for p, _ in pairs if not p["ok"]]
    right = [p for p, _ in pairs if p["ok"]]
    te_p, te_f = median([p["te"] for p, _ in both]), median([f["te"] for _, f in both])
    re_p, re_f = median([p["re"] for p, _ in both]), median([f["re"] for _, f in both])
    if not errors:
        te_p = te_f = re_p = re_f = math.nan
    ratio = lambda a, b: a / b if b and not (math.isnan(a) or math.isnan(b)) else math.nan  # noqa: E731
    return dict(set=label, pairs=len(pairs), pcam_ok=len(right), fpfh_ok=sum(f["ok"] for _, f in pairs),
                both=len(both), te_p=te_p, te_f=te_f, te_ratio=ratio(te_p, te_f),
                re_p=re_p, re_f=re_f, re_ratio=ratio(re_p, re_f),
                s_p=median([p["secs"] for p, _ in pairs]), s_f=median([f["secs"] for _, f in pairs]),
                wrong_flagged=sum(not p["reliable"] for p in wrong), wrong=len(wrong),
                right_flagged=sum(not p["reliable"] for p in right), right=len(right))


COLUMNS = [
    ("set", "set", "{}"), ("pairs", "pairs", "{}"), ("pcam ok", "pcam_ok", "{}"), ("FPFH ok", "fpfh_ok", "{}"),
    ("both ok", "both", "{}"),
    ("TE med pcam", "te_p", "{:.4f}"), ("TE med FPFH", "te_f", "{:.4f}"), ("TE pcam/FPFH", "te_ratio", "{:.2f}"),
    ("RE° med pcam", "re_p", "{:.2f}"), ("RE° med FPFH", "re_f", "{:.2f}"), ("RE pcam/FPFH", "re_ratio", "{:.2f}"),
    ("s/pair pcam", "s_p", "{:.2f}"), ("s/pair FPFH", "s_f", "{:.2f}"),
]


def cells(r: Dict) -> List[str]:
    out = []
    for _, k, f in COLUMNS:
        v = r[k]
        out.append("–" if isinstance(v, float) and math.isnan(v) else f.format(v))
    out.append(f"{r['wrong_flagged']}/{r['wrong']}")
    out.append(f"{r['right_flagged']}/{r['right']}")
    return out


HEAD = [c[0] for c in COLUMNS] + ["wrong flagged", "right flagged"]


def table(rows: List[Dict], md: bool) -> str:
    body = [cells(r) for r in rows]
    if md:
        lines = ["| " + " | ".join(HEAD) + " |", "|" + "---|" * len(HEAD)]
        lines += ["| " + " | ".join(b) + " |" for b in body]
        return "\n".join(lines)
    w = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(HEAD)]
    fmt = lambda cs: "  ".join(c.ljust(w[0]) if i == 0 else c.rjust(w[i]) for i, c in enumerate(cs))  # noqa: E731
    return "\n".join([fmt(HEAD)] + [fmt(b) for b in body])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", metavar="PCAM_OUT[=LIST]",
                    help="real_pairs standard output; LIST: 'real' or the pairs TSV it ran")
    ap.add_argument("--fpfh", action="append", required=True, help="fpfh_pairs.py results TSV (repeatable)")
    ap.add_argument("--markdown", action="store_true", help="markdown tables")
    ap.add_argument("--by-run", action="store_true", help="one table per run")
    args = ap.parse_args(argv)
    fpfh = read_fpfh(args.fpfh)

    groups: "OrderedDict[str, List]" = OrderedDict()
    per_run = []
    cpus = []
    for spec in args.runs:
        path, lst = spec, None
        head, sep, tail = spec.rpartition("=")
        if sep and (tail == "real" or os.path.exists(tail)) and os.path.exists(head):
            path, lst = head, tail
        cpu, matched, only_pcam, only_fpfh = match(path, lst, fpfh)
        cpus.append((path, cpu))
        if only_pcam:
            print(f"warning: {path}: {len(only_pcam)} pcam pairs without an FPFH row, e.g. {only_pcam[0][:2]}",
                  file=sys.stderr)
        if only_fpfh:
            print(f"warning: {path}: {len(only_fpfh)} FPFH pairs of its sets not in the run, "
                  f"e.g. {only_fpfh[0][:2]}", file=sys.stderr)
        tag = list_label(lst)
        run_groups: "OrderedDict[str, List]" = OrderedDict()
        for p, f in matched:
            label = f"{tag}:{p['set']}" if tag else p["set"]
            run_groups.setdefault(p["set"], []).append((p, f))
            groups.setdefault(label, []).append((p, f))
        per_run.append((path, lst, run_groups))

    for path, cpu in cpus:
        print(f"# {path}: {cpu}")
    if args.by_run:
        for path, lst, run_groups in per_run:
            rows = [set_row(s, ps) for s, ps in run_groups.items()]
            rows.append(set_row("all", [x for ps in run_groups.values() for x in ps], errors=False))
            print(f"\n{'### ' if args.markdown else ''}{path}" + (f" (FPFH list {lst})" if lst else ""))
            print(table(rows, args.markdown))
    else:
        rows = [set_row(s, ps) for s, ps in groups.items()]
        rows.append(set_row("all", [x for ps in groups.values() for x in ps], errors=False))
        print()
        print(table(rows, args.markdown))
    print("\nTE in metres; TE / RE: medians over the pairs both got right (not over all sets: their units differ); "
          "s/pair: medians over all pairs (even counts: the mean of the middle two); wrong / right flagged: "
          "pcam's verdict (not reliable) on its wrong / right poses.")


if __name__ == "__main__":
    main()
