"""Failure kinds and paired tests of `fact eval` rollout logs (reports/fall-probe/, issue 17).

    python3 reports/fall-probe/rollouts.py csv ROLLOUTS.jsonl OUT.csv   # one line per rollout
    python3 reports/fall-probe/rollouts.py table A.csv [B.csv ...]      # counts per kind
    python3 reports/fall-probe/rollouts.py paired A.csv B.csv           # A against B, same seeds
    python3 reports/fall-probe/rollouts.py power PA PB N                # P(p < .05) at N each

A force failure that ended before the time limit with its last four trace samples (15 Hz) under
1 N is a jam (a let-go before the seat), one that ended pushing an over-insertion, one that ran
to the limit a timeout. `paired` gives the one-sided Fisher exact test of A's rate over B's (the
paper's test) and the exact McNemar test on the rollouts both ran with the same seed (the same
lock, place and hidden parameters). `power` is the exact power of that Fisher test at level
.05 with N rollouts per method when the true rates are PA and PB: the chance that such a
comparison shows A above B.
"""

import csv
import json
import sys
from math import comb


def kind(r):
    if r["success"]:
        return "success"
    if r["failure"] != "force":
        return r["failure"]
    if r["duration"] >= r.get("timeout", 60.0) - 0.01:
        return "timeout"
    if all(s[2] < 1.0 for s in r["trace"]["force"][-4:]):
        return "jam"
    return "over-insertion"


def read(path):
    with open(path) as f:
        return {int(r["seed"]): r["kind"] for r in csv.DictReader(f)}


def fisher_greater(a, n1, b, n2):
    k, n = a + b, n1 + n2
    return sum(comb(k, i) * comb(n - k, n1 - i) for i in range(a, min(k, n1) + 1)) / comb(n, n1)


def power(pa, pb, n, alpha=0.05):
    pmf = lambda p: [comb(n, k) * p**k * (1 - p) ** (n - k) for k in range(n + 1)]
    fa, fb = pmf(pa), pmf(pb)
    return sum(
        fa[a] * fb[b] for a in range(n + 1) for b in range(n + 1) if fisher_greater(a, n, b, n) < alpha
    )


def main(argv):
    if argv[:1] == ["csv"] and len(argv) == 3:
        with open(argv[1]) as f, open(argv[2], "w", newline="") as out:
            w = csv.writer(out)
            w.writerow(["seed", "kind"])
            for line in f:
                r = json.loads(line)
                w.writerow([r["seed"], kind(r)])
    elif argv[:1] == ["table"] and len(argv) >= 2:
        kinds = ["success", "precision", "jam", "over-insertion", "timeout", "approach"]
        print("| run | " + " | ".join(kinds) + " |")
        print("|---|" + "---:|" * len(kinds))
        for p in argv[1:]:
            got = list(read(p).values())
            print(f"| {p} | " + " | ".join(str(got.count(k)) for k in kinds) + " |")
    elif argv[:1] == ["paired"] and len(argv) == 3:
        a, b = read(argv[1]), read(argv[2])
        sa = sum(v == "success" for v in a.values())
        sb = sum(v == "success" for v in b.values())
        seeds = sorted(set(a) & set(b))
        only_a = sum(a[s] == "success" and b[s] != "success" for s in seeds)
        only_b = sum(b[s] == "success" and a[s] != "success" for s in seeds)
        n = only_a + only_b
        mcnemar = sum(comb(n, i) for i in range(only_a, n + 1)) / 2**n if n else 1.0
        print(f"A {sa}/{len(a)}, B {sb}/{len(b)}: Fisher one-sided p = "
              f"{fisher_greater(sa, len(a), sb, len(b)):.4f}")
        print(f"same seeds ({len(seeds)}): A alone {only_a}, B alone {only_b}: "
              f"exact McNemar one-sided p = {mcnemar:.4f}")
    elif argv[:1] == ["power"] and len(argv) == 4:
        pa, pb, n = float(argv[1]), float(argv[2]), int(argv[3])
        print(f"rates {pa:.3f} against {pb:.3f}, {n} rollouts each: one-sided Fisher p < .05 "
              f"with probability {power(pa, pb, n):.2f}")
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    main(sys.argv[1:])
