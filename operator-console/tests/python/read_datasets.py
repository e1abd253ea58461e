"""Independent readers of `operator-console export`: pyarrow for the LeRobotDataset's parquet
tables, PyAV (FFmpeg) for its videos, h5py + PIL for the RDT / ALOHA HDF5 episodes.

Usage: read_datasets.py LEROBOT_DIR HDF5_DIR. Checks shapes, dtypes, timestamps (consecutive
frames 1/fps apart within LeRobot's 1e-4 s) and frame counts, and prints one JSON summary; any
failed check raises (non-zero exit).
"""

import io
import json
import pathlib
import sys

import av
import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

TOLERANCE_S = 1e-4


def check(cond, what):
    if not cond:
        raise AssertionError(what)


def lerobot(root: pathlib.Path) -> dict:
    info = json.loads((root / "meta/info.json").read_text())
    check(info["codebase_version"] == "v3.0", f"codebase_version {info['codebase_version']}")
    fps = info["fps"]
    feats = info["features"]
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    n = data.num_rows
    check(n == info["total_frames"], f"{n} rows, total_frames {info['total_frames']}")
    for key in ("observation.state", "action"):
        t = data.schema.field(key).type
        check(pa.types.is_list(t) and t.value_type == pa.float32(), f"{key}: {t}")
        dims = feats[key]["shape"][0]
        check(len(feats[key]["names"]) == dims, f"{key}: names")
        lens = set(len(v) for v in data.column(key).to_pylist())
        check(lens == {dims}, f"{key}: lengths {lens}, want {dims}")
    check(data.schema.field("timestamp").type == pa.float32(), "timestamp dtype")
    for key in ("frame_index", "episode_index", "index", "task_index"):
        check(data.schema.field(key).type == pa.int64(), f"{key} dtype")
    ts = np.array(data.column("timestamp").to_pylist(), dtype=np.float64)
    ep = np.array(data.column("episode_index").to_pylist())
    fi = np.array(data.column("frame_index").to_pylist())
    check(list(data.column("index").to_pylist()) == list(range(n)), "index is 0..n")

    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    check(len(episodes) == info["total_episodes"], "episode count")
    lengths = []
    for e in episodes:
        rows = np.nonzero(ep == e["episode_index"])[0]
        check(len(rows) == e["length"], f"episode {e['episode_index']} length")
        check(rows[0] == e["dataset_from_index"] and rows[-1] + 1 == e["dataset_to_index"], "range")
        check(list(fi[rows]) == list(range(len(rows))), "frame_index 0..length")
        d = np.diff(ts[rows])
        check(np.all(np.abs(d - 1.0 / fps) <= TOLERANCE_S), f"timestamps not 1/{fps} apart: {d.min()}..{d.max()}")
        for stat in ("min", "max", "mean", "std", "count"):
            check(f"stats/observation.state/{stat}" in e, f"stats/observation.state/{stat}")
        lengths.append(e["length"])

    tasks = pq.read_table(root / "meta/tasks.parquet")
    check(tasks.schema.pandas_metadata["index_columns"] == ["task"], "tasks: pandas index is task")
    check(tasks.schema.field("task_index").type == pa.int64(), "task_index dtype")
    stats = json.loads((root / "meta/stats.json").read_text())
    check(len(stats["action"]["mean"]) == feats["action"]["shape"][0], "stats.json action mean")

    videos = {}
    for key, f in feats.items():
        if f["dtype"] != "video":
            continue
        path = root / f"videos/{key}/chunk-000/file-000.mp4"
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            check(s.codec_context.name == f["info"]["video.codec"], f"{key}: codec {s.codec_context.name}")
            times, frames, means = [], 0, []
            for frame in c.decode(s):
                check((frame.height, frame.width) == tuple(f["shape"][:2]), f"{key}: frame size")
                check(frame.format.name == f["info"]["video.pix_fmt"], f"{key}: {frame.format.name}")
                times.append(float(frame.time))
                means.append(float(frame.to_ndarray(format="rgb24").mean()))
                frames += 1
        check(frames == n, f"{key}: {frames} frames, {n} rows")
        d = np.diff(np.array(times))
        check(np.all(np.abs(d - 1.0 / fps) <= TOLERANCE_S), f"{key}: frame times not 1/{fps} apart")
        check(abs(times[0]) <= TOLERANCE_S, f"{key}: first frame at {times[0]}")
        img = stats[key]
        check(np.array(img["mean"]).shape == (3, 1, 1) and img["count"] == [frames], f"{key}: stats.json")
        check(abs(np.array(img["mean"]).mean() * 255 - np.mean(means)) < 3.0, f"{key}: stats mean vs decoded")
        videos[key] = {"frames": frames, "codec": s.codec_context.name, "mean_pixel": float(np.mean(means))}
    return {"fps": fps, "frames": n, "episodes": lengths, "tasks": tasks.column("task").to_pylist(), "videos": videos}


def hdf5(root: pathlib.Path) -> dict:
    out = []
    for path in sorted(root.rglob("*.hdf5")):
        instr = json.loads((path.parent / "expanded_instruction_gpt-4-turbo.json").read_text())
        for key in ("instruction", "simplified_instruction", "expanded_instruction"):
            check(key in instr, f"{path}: instruction file lacks {key}")
        with h5py.File(path, "r") as f:
            qpos = f["observations"]["qpos"]
            action = f["action"]
            t = qpos.shape[0]
            check(qpos.shape == (t, 14) and qpos.dtype == np.float32, f"{path}: qpos {qpos.shape} {qpos.dtype}")
            check(action.shape == (t, 14) and action.dtype == np.float32, f"{path}: action {action.shape}")
            sizes = {}
            for cam in ("cam_high", "cam_left_wrist", "cam_right_wrist"):
                d = f["observations"]["images"][cam]
                check(d.shape[0] == t and d.dtype == np.uint8, f"{path}: {cam} {d.shape} {d.dtype}")
                # As the official loader reads a frame: np.frombuffer over the padded row.
                for i in range(t):
                    img = Image.open(io.BytesIO(np.frombuffer(d[i], np.uint8).tobytes()))
                    img.load()
                    sizes[cam] = img.size
            out.append({"file": str(path.relative_to(root)), "steps": t, "instruction": instr["instruction"], "image_sizes": sizes})
    check(out, f"{root}: no .hdf5 episodes")
    return {"episodes": out}


if __name__ == "__main__":
    print(json.dumps({"lerobot": lerobot(pathlib.Path(sys.argv[1])), "hdf5": hdf5(pathlib.Path(sys.argv[2]))}))
