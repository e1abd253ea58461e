"""Manual check: the `lerobot` package's own LeRobotDataset loads an exported folder.

Not run by CI: `pip install lerobot` pulls torch with its CUDA wheels (about 8 GB). Usage, in a
virtual environment with `lerobot` installed:

    python operator-console/tests/python/lerobot_check.py datasets/lerobot

PyAV decodes the videos (`video_backend="pyav"`): LeRobot's default, torchcodec, needs the
system FFmpeg libraries. Prints the episodes, frames, fps, features and the first item's
tensors, and fails on any mismatch with meta/info.json.
"""

import json
import math
import sys
from pathlib import Path

from lerobot.datasets.lerobot_dataset import LeRobotDataset


def main(root: Path) -> None:
    info = json.loads((root / "meta" / "info.json").read_text())
    ds = LeRobotDataset(repo_id="local/rdt-export", root=root, video_backend="pyav")
    print(f"LeRobotDataset: {ds.num_episodes} episodes, {ds.num_frames} frames, {ds.fps} fps")
    assert ds.num_episodes == info["total_episodes"] and ds.num_frames == info["total_frames"]
    assert ds.fps == info["fps"]
    print("features:", ", ".join(sorted(ds.features)))
    item = ds[0]
    for key, value in sorted(item.items()):
        print(f"  {key}: {getattr(value, 'dtype', type(value).__name__)} {tuple(getattr(value, 'shape', ()))}")
    for key, feature in info["features"].items():
        if feature["dtype"] == "video":
            h, w, c = feature["shape"]
            assert tuple(item[key].shape) == (c, h, w), key
        elif feature["dtype"] == "float32":
            # LeRobot gives shape-[1] features as scalars.
            assert item[key].numel() == math.prod(feature["shape"]), key
    last = ds[len(ds) - 1]
    step = 1.0 / ds.fps
    assert abs(float(last["timestamp"]) - int(last["frame_index"]) * step) < 1e-4
    print(f"last: frame {int(last['frame_index'])} at {float(last['timestamp']):.3f} s, task {last['task']!r}")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
