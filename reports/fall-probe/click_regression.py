"""How much the click tells about the demonstrator's next actions beyond the rest of the F/T
and the state (reports/fall-probe):

    python3 reports/fall-probe/click_regression.py runs/jam/check/data/key

On pushing frames (window mean fz over 1 N) whose current window is steady (under 0.5 N of
fall), two regressions fitted on 4 in 5 episodes and scored on the fifth:
- whether the demonstrator lets go within 8 actions (logistic; one action pushing under 0.5 mm),
- the mean push of its first 8 actions (least squares),
each from the frame's "base" features (its window's mean F/T, the mean of its 8 newest history
windows, the state, the step) and from those plus 8 click indicators (a fall of at least 1 N
that stays over 0.5 N, in each of the 8 newest history windows). The click's share is what the
prediction on click frames loses when the indicators are set to zero: an upper bound, for a
linear reader, of what a force encoder could learn to react to.
"""
import glob, os, sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

root = sys.argv[1]
cols = ["episode_index", "observation.wrench", "observation.state", "action"]
t = pa.concat_tables(
    [pq.read_table(f, columns=cols) for f in sorted(glob.glob(os.path.join(root, "data/*/*.parquet")))]
)
ep = np.array(t["episode_index"].to_pylist()).ravel()
W = np.array(t["observation.wrench"].to_pylist(), dtype=np.float32)
S = np.array(t["observation.state"].to_pylist(), dtype=np.float32)
A = np.array(t["action"].to_pylist(), dtype=np.float32)
fz = W[:, :, 2]
fall = np.max(np.maximum.accumulate(fz, axis=1) - fz, axis=1)
mean = W.mean(1)
E, Y, P, B, C = [], [], [], [], []
for e in np.unique(ep):
    idx = np.where(ep == e)[0]
    for i, j in enumerate(idx):
        if mean[j, 2] <= 1.0 or fall[j] >= 0.5:
            continue
        push = -1000 * A[idx[i : i + 8], 2]
        history = [idx[max(0, i - k)] for k in range(1, 9)]
        recent = mean[idx[max(0, i - 8) : i]].mean(0) if i > 0 else mean[j]
        E.append(e)
        Y.append(float((push < 0.5).any()))
        P.append(push.mean())
        B.append(list(mean[j]) + list(recent) + list(S[j]) + [i / 100.0])
        C.append([float(fall[h] >= 1.0 and fz[h].min() >= 0.5 and h != j) for h in history])
E, Y, P, B, C = map(np.array, (E, Y, P, B, C))
B = (B - B.mean(0)) / (B.std(0) + 1e-6)
test = E % 5 == 0
click = C[test].sum(1) > 0
print(f"{root}: {len(Y)} steady pushing frames, {int((C.sum(1) > 0).sum())} with a click in the 8 newest windows")


def with_bias(X):
    return np.hstack([X, np.ones((len(X), 1))])


def logistic(X, y, l2=1e-5, steps=20000, lr=1.0):
    X = with_bias(X)
    w = np.zeros(X.shape[1])
    for _ in range(steps):
        p = 1 / (1 + np.exp(-X @ w))
        w -= lr * (X.T @ (p - y) / len(y) + l2 * w)
    return lambda Z: 1 / (1 + np.exp(-with_bias(Z) @ w))


def least_squares(X, y):
    w, *_ = np.linalg.lstsq(with_bias(X), y, rcond=None)
    return lambda Z: with_bias(Z) @ w


print(f"{'':<34} {'click frames':>13} {'no click':>9} {'click frames, clicks zeroed':>28}")
for what, target, fit in [("lets go within 8 (share)", Y, logistic), ("mean push of 8 (mm)", P, least_squares)]:
    print(f"{what}: demonstrator {target[test][click].mean():.3f} on click frames, {target[test][~click].mean():.3f} without")
    for name, X in [("base", B), ("base + clicks", np.hstack([B, C]))]:
        f = fit(X[~test], target[~test])
        p = f(X[test])
        zeroed = X[test].copy()
        zeroed[:, B.shape[1] :] = 0
        z = f(zeroed)[click].mean() if X.shape[1] > B.shape[1] else float("nan")
        print(f"  {name:<32} {p[click].mean():>13.3f} {p[~click].mean():>9.3f} {z:>28.3f}")
