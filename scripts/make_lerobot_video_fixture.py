#!/usr/bin/env python3
"""Writes the LeRobot video fixture that fact's tests read
(crates/fact-data/tests/fixtures/lerobot-video/), with LeRobot's own dataset writer.

The dataset is what another robot's recording looks like: two cameras stored as AV1 video in
MP4 (LeRobot's default encoder, libsvtav1, yuv420p), of two sizes, named as that robot names
them; a 7-dimensional state `observation.joints`, a 4-dimensional `action`, and F/T as one (6,)
reading per frame, `observation.ft`. Three episodes of 6, 5 and 7 frames at 10 fps, so the
video files hold several episodes one after the other (from_timestamp > 0).

Beside it, `lerobot-video-decoded/<camera>.rgb` holds every frame as LeRobot's own video decoder returns it
(`decode_video_frames`, its pyav backend, at each frame's timestamp with its tolerance), so
fact's decoder can be checked against LeRobot's pixel for pixel.

Run it with the standalone `lerobot-dataset` package (LeRobot's dataset code, 0.4.4 on PyPI),
which needs torch and torchvision:

    python3 -m venv /tmp/lr && /tmp/lr/bin/pip install lerobot-dataset==0.4.4 torch torchvision
    /tmp/lr/bin/python scripts/make_lerobot_video_fixture.py

or with LeRobot itself (0.6.1 on PyPI, Python 3.12), into the second fixture beside it
(`lerobot-video-0.6.1/`, its reference frames in `lerobot-video-0.6.1-decoded/`, decoded by
LeRobot 0.6.1's own `decode_video_frames_pyav`):

    python3.12 -m venv /tmp/lr6 && /tmp/lr6/bin/pip install "lerobot[dataset]==0.6.1"
    /tmp/lr6/bin/python scripts/make_lerobot_video_fixture.py --out crates/fact-data/tests/fixtures/lerobot-video-0.6.1

With `--vcodec h264 --gop 12` (LeRobot 0.6.1 only: its `RGBEncoderConfig`) the cameras are
H.264 (libx264, yuv420p, crf 30) with a key frame every 12 frames, so x264 puts B-frames between
them and the file's decode order differs from its presentation order; that is the H.264
fixture (`lerobot-h264-0.6.1/`, its reference frames in `lerobot-h264-0.6.1-decoded/`):

    /tmp/lr6/bin/python scripts/make_lerobot_video_fixture.py --vcodec h264 --gop 12 \
        --out crates/fact-data/tests/fixtures/lerobot-h264-0.6.1

The output is committed; the tests need neither Python nor the network.

With `--bench DIR` it writes a larger dataset of the same kind to DIR instead, for
`fact bench data` (two cameras of 480 x 640 at 30 fps, as LeRobot records by default, four
episodes of 100 frames; no reference frames):

    /tmp/lr/bin/python scripts/make_lerobot_video_fixture.py --bench /tmp/video-bench
    cargo run --release -- bench data --dataset /tmp/video-bench --config T.toml
"""

import json
import shutil
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "crates/fact-data/tests/fixtures/lerobot-video"
FPS = 10
LENS = [6, 5, 7]
CAMERAS = {"observation.images.front": (36, 48), "observation.images.hand": (32, 32)}


def picture(h, w, e, f, c):
    """A smooth picture that moves with the frame: gradients plus a moving square, so AV1 at
    LeRobot's settings keeps it close and a wrong frame is easy to tell."""
    y, x = np.mgrid[0:h, 0:w]
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = (x * 255 // max(w - 1, 1) + 20 * f) % 256
    img[..., 1] = (y * 255 // max(h - 1, 1) + 40 * e) % 256
    img[..., 2] = 60 + 30 * c
    s = 4 + f % 3
    y0, x0 = (2 + 2 * f) % (h - s), (3 + 3 * f + 5 * e) % (w - s)
    img[y0 : y0 + s, x0 : x0 + s] = [250, 250, 20]
    return img


def decode_like_lerobot(path, timestamps, tolerance_s):
    """LeRobot's `decode_video_frames_torchvision` with its pyav backend, written against PyAV
    directly because the torchvision.io.VideoReader it calls is gone from current torchvision
    (and torchcodec, LeRobot's other backend, needs FFmpeg's shared libraries installed): seek
    to the key frame before the first timestamp, decode up to the last, take for each
    timestamp the closest decoded frame, which must lie within tolerance_s; the frames as
    VideoReader gave them, `frame.to_rgb().to_ndarray()`."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        container.seek(int(min(timestamps) / stream.time_base), stream=stream, any_frame=False, backward=True)
        loaded, loaded_ts = [], []
        for frame in container.decode(stream):
            t = float(frame.pts * stream.time_base)
            loaded.append(frame.to_rgb().to_ndarray())
            loaded_ts.append(t)
            if t >= max(timestamps):
                break
    out = []
    for q in timestamps:
        d = [abs(q - t) for t in loaded_ts]
        k = int(np.argmin(d))
        assert d[k] < tolerance_s, (q, loaded_ts)
        out.append(loaded[k])
    return np.stack(out)


def lerobot_decoder():
    """LeRobot's own PyAV decoder where the installed package has one (0.6), as uint8 frames
    (height, width, 3); None for the standalone 0.4.4 package, whose decoder needs the
    torchvision VideoReader that current torchvision lacks."""
    try:
        from lerobot.datasets.video_utils import decode_video_frames_pyav
    except ImportError:
        return None

    def decode(path, timestamps, tolerance_s):
        frames = decode_video_frames_pyav(path, timestamps, tolerance_s, return_uint8=True)
        return frames.permute(0, 2, 3, 1).numpy()

    return decode


def main():
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError:
        from ledataset.datasets.lerobot_dataset import LeRobotDataset

    global OUT, FPS, LENS, CAMERAS
    if "--out" in sys.argv:
        OUT = Path(sys.argv[sys.argv.index("--out") + 1]).resolve()
    bench = "--bench" in sys.argv
    if bench:
        OUT = Path(sys.argv[sys.argv.index("--bench") + 1]).resolve()
        FPS, LENS = 30, [100] * 4
        CAMERAS = {"observation.images.front": (480, 640), "observation.images.hand": (480, 640)}
    if OUT.exists():
        shutil.rmtree(OUT)
    features = {
        k: {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
        for k, (h, w) in CAMERAS.items()
    }
    features["observation.joints"] = {"dtype": "float32", "shape": (7,), "names": [f"j{i}" for i in range(7)]}
    features["action"] = {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "grip"]}
    features["observation.ft"] = {
        "dtype": "float32",
        "shape": (6,),
        "names": ["fx", "fy", "fz", "tx", "ty", "tz"],
    }
    encoder = {}
    if "--vcodec" in sys.argv:
        from lerobot.configs.video import RGBEncoderConfig

        gop = int(sys.argv[sys.argv.index("--gop") + 1]) if "--gop" in sys.argv else 2
        vcodec = sys.argv[sys.argv.index("--vcodec") + 1]
        encoder["rgb_encoder"] = RGBEncoderConfig(vcodec=vcodec, g=gop)
    ds = LeRobotDataset.create(
        repo_id="fact/lerobot-video-fixture", fps=FPS, features=features, root=OUT, use_videos=True, **encoder
    )
    for e, n in enumerate(LENS):
        for f in range(n):
            v = e * 100 + f
            frame = {k: picture(h, w, e, f, c) for c, (k, (h, w)) in enumerate(CAMERAS.items())}
            frame["observation.joints"] = np.array([v * 0.01 + i for i in range(7)], np.float32)
            frame["action"] = np.array([0.1 * i + 0.001 * v for i in range(4)], np.float32)
            frame["observation.ft"] = np.array([v + 0.1 * c for c in range(6)], np.float32)
            frame["task"] = "wipe the table" if e % 2 == 0 else "press the button"
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    if bench:
        return

    # Every frame as LeRobot decodes it, at the timestamps its loader asks for.
    loaded = LeRobotDataset("fact/lerobot-video-fixture", root=OUT, video_backend="pyav")
    decode = lerobot_decoder() or decode_like_lerobot
    out = {}
    for k in CAMERAS:
        frames = []
        for e, n in enumerate(LENS):
            ep = loaded.meta.episodes[e]
            start = ep[f"videos/{k}/from_timestamp"]
            path = loaded.root / loaded.meta.get_video_file_path(e, k)
            ts = [start + f / FPS for f in range(n)]
            frames.append(decode(path, ts, loaded.tolerance_s))
        out[k] = np.concatenate(frames)
        # What was written, for the record: how far the AV1 round trip is from the source.
        src = np.stack([picture(*CAMERAS[k], e, f, list(CAMERAS).index(k)) for e, n in enumerate(LENS) for f in range(n)])
        d = np.abs(out[k].astype(int) - src.astype(int))
        print(f"{k}: video round trip, max |diff| {d.max()}, mean {d.mean():.2f}", file=sys.stderr)
    dec = OUT.parent / f"{OUT.name}-decoded"
    if dec.exists():
        shutil.rmtree(dec)
    dec.mkdir()
    for k, v in out.items():
        # Raw RGB, frames x height x width x 3, in the dataset's frame order.
        (dec / f"{k}.rgb").write_bytes(np.ascontiguousarray(v).tobytes())
    info = json.loads((OUT / "meta/info.json").read_text())
    print(json.dumps(info["features"], indent=1)[:2000], file=sys.stderr)


if __name__ == "__main__":
    main()
