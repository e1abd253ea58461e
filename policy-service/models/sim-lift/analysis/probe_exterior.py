"""How well does the first exterior frame of a lift demonstration tell where the picking arm grasps?

MODEL.md, stage 4. For each demonstration, the target is the expert's commanded joint 1-3 of the
named arm at the tick its gripper starts to close (the arm is then at the cube). Two readouts of
the first exterior frame, both at the policy's 96 px (padded to square with grey, bicubic):

  * linear: ridge regression on the pixel-cell features (the mean colour of each 4 x 4 px cell,
    what `policy-service designed-tower --design pixel-cells` computes), gated by the
    instruction's colour;
  * centroid: the named colour's pixel centroid, then a cubic in (u, v). The colour is found by
    a threshold, so this is the best a policy could do from this view alone.

Every fifth seed is held out. Needs python3 with numpy, pillow, mcap and mcap-protobuf-support.

    python3 probe_exterior.py 'demos3/lift_*/*.mcap'
"""

import glob
import io
import re
import sys

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from PIL import Image

COLOURS = {"red": 0, "green": 1, "blue": 2}


def policy_view(jpeg):
    """The exterior frame as the policy sees it, in [-1, 1]."""
    img = Image.open(io.BytesIO(jpeg)).convert("RGB")
    w, h = img.size
    square = Image.new("RGB", (max(w, h),) * 2, (127, 127, 127))
    square.paste(img, ((max(w, h) - w) // 2, (max(w, h) - h) // 2))
    return np.asarray(square.resize((96, 96), Image.BICUBIC), dtype=np.float32) / 127.5 - 1


def read(path):
    side_of = re.search(r"lift_(red|green|blue)_(left|right)_s(\d+)", path)
    colour, side, seed = side_of.group(1), side_of.group(2), int(side_of.group(3))
    reader = make_reader(open(path, "rb"), decoder_factories=[DecoderFactory()])
    frame, commands = None, []
    topics = ["rdt/aloha_sim/cam/exterior", "rdt/aloha_sim/command"]
    for _, channel, _, msg in reader.iter_decoded_messages(topics=topics):
        if channel.topic.endswith("exterior"):
            frame = frame if frame is not None else policy_view(bytes(msg.data))
        else:
            commands.append(list(msg.position))
    commands = np.array(commands)
    arm = 0 if side == "left" else 7
    gripper = commands[:, arm + 6]
    closing = gripper < 0.9 * gripper[0]
    tick = int(np.argmax(closing)) if closing.any() else len(gripper) - 1
    return frame, COLOURS[colour], side, seed, commands[tick, arm : arm + 3]


def main(pattern):
    rows = [read(p) for p in sorted(glob.glob(pattern))]
    print(f"{len(rows)} demonstrations")
    for side in ("left", "right"):
        mine = [r for r in rows if r[2] == side]
        frames = np.stack([r[0] for r in mine])
        colour = np.array([r[1] for r in mine])
        held_out = np.array([r[3] % 5 == 0 for r in mine])
        y = np.stack([r[4] for r in mine])
        n = len(mine)
        cells = frames.reshape(n, 24, 4, 24, 4, 3).mean(axis=(2, 4)).reshape(n, -1)
        gated = np.zeros((n, 3 * cells.shape[1]), np.float32)
        for k in range(3):
            gated[colour == k, k * cells.shape[1] : (k + 1) * cells.shape[1]] = cells[colour == k]
        linear = np.hstack([gated, np.eye(3)[colour], np.ones((n, 1))])
        centroids = []
        for f, k in zip(frames, colour):
            others = [j for j in range(3) if j != k]
            v, u = np.nonzero(f[..., k] - f[..., others].max(-1) > 0.3)
            centroids.append((u.mean() / 96, v.mean() / 96))
        u, v = np.array(centroids).T
        cubic = np.stack([u**i * v**j for i in range(4) for j in range(4 - i)], 1)
        tr, te = ~held_out, held_out
        a = linear[tr]
        w = np.linalg.solve(a.T @ a + np.eye(a.shape[1]), a.T @ y[tr])
        lin_err = np.abs(linear[te] @ w - y[te])
        w = np.linalg.lstsq(cubic[tr], y[tr], rcond=None)[0]
        cen_err = np.abs(cubic[te] @ w - y[te])
        fmt = lambda x: " ".join(f"{v:.3f}" for v in x)
        # A few episodes whose first close is not the final grasp dominate the RMS; the median
        # and 90th percentile say what most episodes allow.
        stats = lambda e: f"{fmt(np.sqrt((e**2).mean(0)))} | joint 1 median {np.median(e[:, 0]):.3f} p90 {np.percentile(e[:, 0], 90):.3f}"
        print(f"{side} arm, {te.sum()} held out; joint 1-3 RMS error (rad) | joint 1 abs error")
        print(f"  spread of the targets     {fmt(y[te].std(0))}")
        print(f"  linear on pixel cells     {stats(lin_err)}")
        print(f"  colour centroid, cubic    {stats(cen_err)}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "demos3/lift_*/*.mcap")
