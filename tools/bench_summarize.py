#!/usr/bin/env python3
"""Medians of tools/bench_vs_torch.sh output: one row per (who, bench, threads).

Usage: summarize.py LOG
"""
import json
import statistics
import sys
from collections import defaultdict


def main() -> int:
    rows = defaultdict(list)
    for line in open(sys.argv[1]):
        parts = line.split(" ", 3)
        if len(parts) < 4:
            continue
        who, bench, threads, js = parts
        try:
            d = json.loads(js)
        except json.JSONDecodeError:
            continue
        rows[(bench, threads, who)].append(d)
    print("| bench | threads | who | runs | train rays/s | train rays/CPU-s | render rays/s | pose net fwd ms | pose net train ms |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (bench, threads, who), ds in sorted(rows.items()):
        med = lambda k: statistics.median(d[k] for d in ds) if all(k in d for d in ds) else None
        sub = lambda a, b: statistics.median(d[a][b] for d in ds) if all(a in d for d in ds) else None
        fwd = sub("forward", "wall_ms_median")
        trn = sub("train_step", "wall_ms_median")
        fmt = lambda v: "" if v is None else f"{v:g}"
        print(f"| {bench} | {threads} | {who} | {len(ds)} | {fmt(med('train_rays_per_s'))} | {fmt(med('train_rays_per_cpu_s'))} | {fmt(med('render_rays_per_s'))} | {fmt(fwd)} | {fmt(trn)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
