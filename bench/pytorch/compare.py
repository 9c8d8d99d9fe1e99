#!/usr/bin/env python3
"""fact against its PyTorch replica, side by side on this machine.

Runs `fact bench policy --json` and `replica.py --json` in alternating rounds (so that a
machine that slows down or speeds up during the run weighs on both alike) and prints the
medians: sampling p50 on one thread (FACT's rollout call too), training samples/s at the
given batch on two threads, and fact's training rate over PyTorch's.

    python bench/pytorch/compare.py --rounds 4
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def run_json(cmd: list[str]) -> list[dict]:
    # The replica's (its module imports torch, which this script runs beside anyway).
    sys.path.insert(0, HERE)
    from replica import run_json as run

    return run(cmd, "compare")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fact", default="target/release/fact")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--layers", type=int, default=None)
    ap.add_argument("--methods", default="none,fact,tavla,forcevla")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--iters", type=int, default=200, help="timed sampling calls per method and round")
    ap.add_argument("--train-steps", type=int, default=10, help="timed training steps per method and round (0: none)")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    common = ["--preset", args.preset, "--methods", args.methods, "--iters", str(args.iters), "--batch", str(args.batch)]
    if args.layers is not None:
        common += ["--layers", str(args.layers)]
    fact_cmd = [args.fact, "bench", "policy", *common, "--train-steps", str(args.train_steps), "--extra-tokens", "0", "--uncached-iters", "0", "--json"]
    torch_cmd = [sys.executable, os.path.join(HERE, "replica.py"), "--fact", args.fact, *common, "--train-steps", str(args.train_steps), "--json"]
    fact_runs, torch_runs = [], []
    for r in range(args.rounds):
        print(f"round {r + 1}/{args.rounds}: fact, then PyTorch", file=sys.stderr)
        fact_runs.append(run_json(fact_cmd))
        torch_runs.append(run_json(torch_cmd))

    def med(runs, method, key, label_key="method"):
        vals = [row[key] for run in runs for row in run if row.get(label_key) == method and row.get(key) is not None]
        return statistics.median(vals) if vals else None

    rows = []
    for m in [x.strip() for x in args.methods.split(",") if x.strip()]:
        row = dict(
            method=m,
            fact_sample_p50_ms=med(fact_runs, m, "sample_p50_ms"),
            fact_rollout_p50_ms=med(fact_runs, f"{m} rollout", "sample_p50_ms"),
            torch_sample_p50_ms=med(torch_runs, m, "sample_p50_ms"),
            torch_rollout_p50_ms=med(torch_runs, m, "rollout_p50_ms"),
            fact_train_samples_per_s=med(fact_runs, m, "train_samples_per_s"),
            torch_train_samples_per_s=med(torch_runs, m, "train_samples_per_s"),
        )
        f, t = row["fact_train_samples_per_s"], row["torch_train_samples_per_s"]
        row["train_ratio"] = f / t if f and t else None
        rows.append(row)
    torch_version = torch_runs[0][0].get("torch", "?") if torch_runs and torch_runs[0] else "?"
    if args.json:
        print(json.dumps(dict(preset=args.preset, layers=args.layers, rounds=args.rounds, torch=torch_version, rows=rows), indent=2))
        return

    def fmt(v, spec):
        return "-" if v is None else format(v, spec)

    print(f"preset {args.preset}{'' if args.layers is None else f', {args.layers} layers'}; medians of {args.rounds} alternating rounds; PyTorch {torch_version} eager")
    print("| method | fact sampling p50 (1 thread) | PyTorch p50 | fact training samples/s (batch %d, 2 threads) | PyTorch | fact / PyTorch |" % args.batch)
    print("|---|---|---|---|---|---|")
    for r in rows:
        fs = fmt(r["fact_sample_p50_ms"], ".2f") + " ms"
        ts = fmt(r["torch_sample_p50_ms"], ".2f") + " ms"
        if r["fact_rollout_p50_ms"] is not None:
            fs += f" (rollout {r['fact_rollout_p50_ms']:.2f})"
        if r["torch_rollout_p50_ms"] is not None:
            ts += f" (rollout {r['torch_rollout_p50_ms']:.2f})"
        print(f"| {r['method']} | {fs} | {ts} | {fmt(r['fact_train_samples_per_s'], '.0f')} | {fmt(r['torch_train_samples_per_s'], '.0f')} | {fmt(r['train_ratio'], '.2f')} |")


if __name__ == "__main__":
    main()
