"""Does a policy's grasp follow the named cube? MODEL.md, stage 5.

For each closed-loop episode of a lift (an `operator-console eval` folder) and the scripted
expert's episode on the same task and seed (an `operator-console collect` folder of the same
seeds), the named arm's commanded base yaw at the tick its gripper starts to close. The six
instructions share one scene distribution, so on one seed the expert's grasp for each colour
marks where that cube is. Prints, per arm and requested colour, the correlation of the policy's
grasp with the expert's for each colour. Needs python3 with numpy, mcap, mcap-protobuf-support.

    python3 grasp_vs_expert.py EVAL_DIR EXPERT_DIR
"""

import glob
import os
import sys

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

COLOURS = ("red", "green", "blue")


def grasp_yaw(path, arm):
    reader = make_reader(open(path, "rb"), decoder_factories=[DecoderFactory()])
    topics = ["rdt/aloha_sim/command"]
    commands = np.array([list(m.position) for _, _, _, m in reader.iter_decoded_messages(topics=topics)])
    gripper = commands[:, arm + 6]
    closing = gripper < 0.9 * gripper[0]
    tick = int(np.argmax(closing)) if closing.any() else len(gripper) - 1
    return commands[tick, arm]


def main(eval_dir, expert_dir):
    for side, arm in (("left", 0), ("right", 7)):
        for asked in COLOURS:
            line = f"{side:5s} asked {asked:5s}:"
            for cube in COLOURS:
                pairs = []
                for policy in sorted(glob.glob(os.path.join(eval_dir, f"lift_{asked}_{side}_s*.mcap"))):
                    seed = policy.rsplit("_s", 1)[1]
                    expert = os.path.join(expert_dir, f"lift_{cube}_{side}_s{seed}")
                    if os.path.exists(expert):
                        pairs.append((grasp_yaw(policy, arm), grasp_yaw(expert, arm)))
                if len(pairs) > 2:
                    p, e = np.array(pairs).T
                    line += f"  {cube} cube: corr {np.corrcoef(p, e)[0, 1]:+.2f} (n={len(p)})"
            print(line)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
