#!/usr/bin/env python3
"""Where in tau the force path learns (issue 17): reads a run's metrics.jsonl written with
`diag_every` > 0 (`force_grad_share`: each tau bin's share of the gradient norm of the force
path's own parameters, beside `grad_share` for the whole model), averages the diagnostic steps
from --from on, and weighs the per-bin gradient by each schedule's probability of the bin.

    python3 force_grad.py RUN/metrics.jsonl [--from 500]

Trained under the uniform schedule every bin holds a tenth of the batch, so a bin's share is
what a sample of that tau teaches; a schedule then gets, per batch, sum_k p(k) g(k). The
figures are per-bin gradient norms of the bin's summed loss, so they scale between sqrt(n)
and n with the bin's count n; the weighting takes them as per-sample (linear in n).
Python's standard library only."""

import json
import math
import sys
from statistics import NormalDist

BINS = 10


def cdf_ln(m, s=1.0):
    n = NormalDist()
    # tau = sigmoid(s z - m): P(tau < x) = Phi((logit(x) + m) / s)
    return lambda x: 0.0 if x <= 0 else 1.0 if x >= 1 else n.cdf((math.log(x / (1 - x)) + m) / s)


SCHEDULES = {
    "Logit-Normal m = 1.5 (FACT)": cdf_ln(1.5),
    "Logit-Normal m = 1.0": cdf_ln(1.0),
    "Logit-Normal m = 0.5": cdf_ln(0.5),
    "Logit-Normal m = 0": cdf_ln(0.0),
    "uniform": lambda x: min(max(x, 0.0), 1.0),
    "Beta(1.5, 1) (pi0.5)": lambda x: min(max(x, 0.0), 1.0) ** 1.5,
    "0.7 LN m = 1.5 + 0.3 Beta": lambda x: 0.7 * cdf_ln(1.5)(x) + 0.3 * min(max(x, 0.0), 1.0) ** 1.5,
}


def main():
    path = sys.argv[1]
    start = int(sys.argv[sys.argv.index("--from") + 1]) if "--from" in sys.argv else 500
    rows = [json.loads(l) for l in open(path)]
    diag = [r for r in rows if r.get("force_grad_share") and r["step"] >= start]
    if not diag:
        sys.exit(f"{path}: no diagnostic steps with force_grad_share from step {start}")
    mean = lambda key: [sum(r[key][k] for r in diag) / len(diag) for k in range(BINS)]
    force, whole = mean("force_grad_share"), mean("grad_share")
    taus = [sum(r["tau_share"][k] for r in diag) / len(diag) for k in range(BINS)]
    print(f"{path}: {len(diag)} diagnostic steps from step {start}")
    print("tau bin     batch share  whole model's gradient  force path's gradient")
    for k in range(BINS):
        print(f"[{k/10:.1f}, {(k+1)/10:.1f})   {taus[k]:.3f}        {whole[k]:.3f}                   {force[k]:.3f}")
    per_sample = [force[k] / max(taus[k], 1e-9) for k in range(BINS)]
    uniform = sum(0.1 * g for g in per_sample)
    print("\nschedule                      mass < 0.2   force gradient < 0.2   force gradient per batch (uniform = 1)")
    for name, cdf in SCHEDULES.items():
        p = [cdf((k + 1) / 10) - cdf(k / 10) for k in range(BINS)]
        g = [pk * gk for pk, gk in zip(p, per_sample)]
        print(f"{name:<30}{100*sum(p[:2]):6.1f} %      {100*sum(g[:2])/sum(g):6.1f} %              {sum(g)/uniform:.2f}")


if __name__ == "__main__":
    main()
