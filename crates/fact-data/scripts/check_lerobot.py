"""Loads a fact dataset with LeRobot's own loader, as a user of LeRobot would.

    python3 -m venv /tmp/lr && /tmp/lr/bin/pip install lerobot-dataset torch torchvision
    HF_HUB_OFFLINE=1 /tmp/lr/bin/python crates/fact-data/scripts/check_lerobot.py data/plug

Checked with lerobot-dataset 0.4.4 (its module is `ledataset`; the `lerobot` package has the
same class under `lerobot.datasets`) and with LeRobot 0.6.1 (Python 3.12:
`python3.12 -m venv /tmp/lr6 && /tmp/lr6/bin/pip install "lerobot[dataset]==0.6.1"`). Not part
of CI: torch alone is several GB.

It also recomputes the numeric features' statistics with LeRobot's own `compute_episode_stats`
and `aggregate_stats` and compares them with the dataset's `stats.json`.

A dataset written with `fact collect --video` is read through LeRobot's video decoder. With
`--against DIR` (the same collection written without `--video`: same task, episodes and
seed) every 7th frame's cameras as LeRobot decodes them are compared with the PNG images, and
the other features must be equal:

    fact collect --task key --episodes 2 --video --out /tmp/vk
    fact collect --task key --episodes 2 --out /tmp/pk
    HF_HUB_OFFLINE=1 /tmp/lr6/bin/python crates/fact-data/scripts/check_lerobot.py /tmp/vk --against /tmp/pk
"""

import sys

import numpy as np

try:
    from ledataset.datasets.lerobot_dataset import LeRobotDataset
except ImportError:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

root = sys.argv[1]
ds = LeRobotDataset("local/fact", root=root, video_backend="pyav")
item = ds[len(ds) // 2]
shapes = {k: tuple(v.shape) for k, v in item.items() if hasattr(v, "shape")}
assert shapes["observation.wrench"] == (27, 6), shapes
assert shapes["observation.images.wrist"][0] == 3, shapes
sub = LeRobotDataset(
    "local/fact",
    root=root,
    episodes=[0],
    delta_timestamps={"action": [i / ds.fps for i in range(16)], "observation.wrench": [-1 / ds.fps, 0.0]},
)
x = sub[0]
assert tuple(x["action"].shape)[0] == 16 and tuple(x["observation.wrench"].shape) == (2, 27, 6)
print(f"{root}: {len(ds)} frames, {ds.num_episodes} episodes; task {item['task']!r}; {shapes}")
print("episode subset with delta_timestamps:", len(sub), "frames; ok")

if "--against" in sys.argv:
    png = LeRobotDataset("local/fact-png", root=sys.argv[sys.argv.index("--against") + 1])
    assert len(png) == len(ds), (len(png), len(ds))
    cams = [k for k, f in ds.features.items() if f["dtype"] in ("video", "image")]
    means, worst = [], 0.0
    for i in list(range(0, len(ds), 7)) + [len(ds) - 1]:
        a, b = ds[i], png[i]
        for k in cams:
            d = np.abs((a[k].numpy() * 255).round() - (b[k].numpy() * 255).round())
            means.append(d.mean())
            worst = max(worst, float(d.max()))
        for k in ("observation.state", "observation.wrench", "action", "timestamp"):
            assert np.allclose(a[k].numpy(), b[k].numpy()), (i, k)
    print(
        f"against {png.root}: {len(means)} frame-camera pairs, mean |decoded - PNG| "
        f"{np.mean(means):.2f} levels (worst frame {np.max(means):.2f}, worst pixel {worst:.0f}); "
        "other features equal"
    )

# The numeric features' statistics as LeRobot's own `compute_episode_stats` and
# `aggregate_stats` make them from the data files, against the dataset's `stats.json`: shapes
# and counts equal, means and extremes within float rounding (quantiles are left out: LeRobot
# estimates them from histograms, fact computes them exactly).
try:
    from ledataset.datasets.compute_stats import aggregate_stats, compute_episode_stats
except ImportError:
    from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats

numeric = {
    k: f
    for k, f in ds.features.items()
    if f["dtype"] not in ("video", "image", "string") and k in ds.meta.stats
}
table = ds.hf_dataset.with_format("numpy")
per_episode = []
for e in range(ds.num_episodes):
    rows = table.filter(lambda r: r["episode_index"] == e)
    per_episode.append(
        compute_episode_stats({k: np.stack(rows[k]) for k in numeric}, numeric)
    )
theirs = aggregate_stats(per_episode)
for k in numeric:
    mine = ds.meta.stats[k]
    for s in ("mean", "std", "min", "max", "count"):
        a, b = np.asarray(mine[s]), np.asarray(theirs[k][s])
        assert a.shape == b.shape, (k, s, a.shape, b.shape)
        assert np.allclose(a, b, rtol=1e-4, atol=1e-4), (k, s, a, b)
print(f"stats.json: {sorted(numeric)} as LeRobot's compute_episode_stats + aggregate_stats give them")
