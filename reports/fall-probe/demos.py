"""What the key's demonstrations say after a fall in the F/T stream (reports/fall-probe).

    python3 reports/fall-probe/demos.py runs/jam/check/data/key

Pushing frames (window mean fz over 1 N), by where a fall of at least 1 N within one window
lies: in the current window, in one of the 8 newest history windows (the current one steady,
under 0.5 N of fall), 9-30 windows back, or nowhere in the last 30. For each, the share whose
next 8 demonstrator actions let go (one pushing under 0.5 mm): what `fact probe force --fall 1`
calls the demonstrator's. The history falls split by how low they go (a click keeps the
friction's push above 0.5 N, a slip drops to zero). Last, the normalised F/T signal at the
click-like falls against steady sliding (the dataset's mean/std normalisation, as training).
"""
import glob, json, os, sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

root = sys.argv[1]
cols = ["episode_index", "observation.wrench", "action"]
t = pa.concat_tables(
    [pq.read_table(f, columns=cols) for f in sorted(glob.glob(os.path.join(root, "data/*/*.parquet")))]
)
ep = np.array(t["episode_index"].to_pylist()).ravel()
W = np.array(t["observation.wrench"].to_pylist(), dtype=np.float32)
A = np.array(t["action"].to_pylist(), dtype=np.float32)
fz = W[:, :, 2]
fall = np.max(np.maximum.accumulate(fz, axis=1) - fz, axis=1)
low = fz.min(1)
mean = fz.mean(1)
kinds = {}
for e in np.unique(ep):
    idx = np.where(ep == e)[0]
    for i, j in enumerate(idx):
        if mean[j] <= 1.0:
            continue
        let_go = bool((-1000 * A[idx[i : i + 8], 2] < 0.5).any())
        h8, h30 = idx[max(0, i - 8) : i], idx[max(0, i - 30) : i]
        if fall[j] >= 1.0:
            k = "current window"
        elif fall[j] < 0.5 and len(h8) and fall[h8].max() >= 1.0:
            newest = h8[fall[h8] >= 1.0][-1]
            k = "history, click-like (stays over 0.5 N)" if low[newest] >= 0.5 else "history, to zero (a slip)"
        elif len(h30) == 0 or fall[h30].max() < 0.5:
            k = "nowhere in 30 windows"
        else:
            k = "9-30 windows back, or under 1 N"
        kinds.setdefault(k, []).append(let_go)
print(f"{root}: {len(ep)} frames, {len(np.unique(ep))} episodes")
print(f"{'fall in':<42} {'frames':>7} {'let go within 8':>16}")
for k in sorted(kinds):
    print(f"{k:<42} {len(kinds[k]):>7} {np.mean(kinds[k]):>16.2f}")
st = json.load(open(os.path.join(root, "meta/stats.json")))["observation.wrench"]
N = (W - np.array(st["mean"])) / np.array(st["std"])
steady = (mean > 1.5) & (fall < 0.3)
click = (fall >= 1.0) & (low >= 0.5) & (mean > 1.0)
print("fz std over the dataset (N): %.2f; a click's fall in std units: %.2f"
      % (np.array(st["std"])[0, 2], np.median(fall[click] / np.array(st["std"])[0, 2])))
print("within-window std of the normalised axes (fx fy fz tx ty tz):")
print("  steady sliding", np.round(N[steady].std(axis=1).mean(0), 2))
print("  click-like    ", np.round(N[click].std(axis=1).mean(0), 2))
