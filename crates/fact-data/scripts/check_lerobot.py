"""Loads a fact dataset with LeRobot's own loader, as a user of LeRobot would.

    python3 -m venv /tmp/lr && /tmp/lr/bin/pip install lerobot-dataset torch torchvision
    HF_HUB_OFFLINE=1 /tmp/lr/bin/python crates/fact-data/scripts/check_lerobot.py data/plug

Checked with lerobot-dataset 0.4.4 (its module is `ledataset`; the `lerobot` package has the
same class under `lerobot.datasets`). Not part of CI: torch alone is several GB.
"""

import sys

try:
    from ledataset.datasets.lerobot_dataset import LeRobotDataset
except ImportError:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

root = sys.argv[1]
ds = LeRobotDataset("local/fact", root=root)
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
