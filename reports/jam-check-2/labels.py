"""Labels where the felt push is light: for each LeRobot dataset given (a folder with data/ and
meta/), the frames after the push began (a window mean over 1.5 N along the sensor's z, on the
lock or in it) whose felt push is under 1 N, and what their labels say: search (a lateral move,
the labeller's spiral on the rim), push (straight down; how hard, in mm of offset at 1.5 N/mm)
or let go. Needs pyarrow and numpy.

    python3 reports/jam-check-2/labels.py runs/jam/check2/data/key \
        runs/jam/check2/runs/fact/key/dagger-1/data runs/jam/check2/runs/fact/key/dagger-2/data
"""
import glob
import sys

import numpy as np
import pyarrow.parquet as pq


def light_push_labels(path):
    frames, labels = 0, []
    for f in sorted(glob.glob(f"{path}/data/chunk-*/*.parquet")):
        df = pq.read_table(f, columns=["episode_index", "observation.wrench", "action"]).to_pandas()
        for _, g in df.groupby("episode_index"):
            fz = np.array([np.mean(np.stack(list(w)).reshape(-1, 6)[:, 2]) for w in g["observation.wrench"]])
            a = np.stack(g["action"].values)[:, :3] * 1000.0
            began = np.maximum.accumulate(fz > 1.5)
            frames += len(a)
            labels.extend(a[began & (fz < 1.0)])
    return frames, np.array(labels).reshape(-1, 3)


for path in sys.argv[1:]:
    n, lab = light_push_labels(path)
    lateral = np.hypot(lab[:, 0], lab[:, 1]) > 1e-3
    letgo = ~lateral & (lab[:, 2] >= -0.2)
    push = ~lateral & ~letgo
    dz = lab[push, 2]
    print(
        f"{path}: {n} frames, {len(lab)} ({100 * len(lab) / n:.1f} %) light after the push began; "
        f"labels: search {100 * lateral.mean():.0f} %, let go {100 * letgo.mean():.0f} %, "
        f"push {100 * push.mean():.0f} % (median {np.median(dz):.2f} mm, "
        f"harder than 1.5 mm {100 * np.mean(dz < -1.5):.0f} %)"
    )
