"""How far from the expert's does a policy's grasp land? MODEL.md, Evaluation.

For each closed-loop lift episode (an `operator-console eval` folder) that has a scripted-expert
episode of the same task and seed (an `operator-console collect` folder), the named arm's
commanded base yaw and shoulder at the tick its gripper starts to close, the policy's minus
the expert's, and where the policy's gripper ended (about 2.4 when it holds a cube, the closed
command when it closed on nothing: 0 for stage 10, 0.29 since stage 11's gripper margin). Then the mean and RMS yaw error, the slope of the policy's yaw against the
expert's (1 when the grasp follows the named cube), and the shoulder's RMS error. Needs python3
with numpy, mcap, mcap-protobuf-support.

    python3 grasp_error.py EVAL_DIR EXPERT_DIR
"""

import glob
import os
import sys

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def positions(path, topic):
    reader = make_reader(open(path, "rb"), decoder_factories=[DecoderFactory()])
    return np.array([list(m.position) for _, _, _, m in reader.iter_decoded_messages(topics=[topic])])


def grasp(path, arm):
    """Commanded base yaw and shoulder when the gripper starts to close, and the final gripper."""
    commands = positions(path, "rdt/aloha_sim/command")
    states = positions(path, "rdt/aloha_sim/joint_state")
    gripper = commands[:, arm + 6]
    closing = gripper < 0.9 * gripper[0]
    tick = int(np.argmax(closing)) if closing.any() else len(gripper) - 1
    return commands[tick, arm], commands[tick, arm + 1], states[-1, arm + 6]


def main(eval_dir, expert_dir):
    rows = []
    for policy in sorted(glob.glob(os.path.join(eval_dir, "lift_*_s*.mcap"))):
        name = os.path.basename(policy)
        expert = os.path.join(expert_dir, name)
        if not os.path.exists(expert):
            continue
        arm = 0 if name.split("_")[2] == "left" else 7
        (yaw, shoulder, end), (e_yaw, e_shoulder, _) = grasp(policy, arm), grasp(expert, arm)
        rows.append((yaw, e_yaw, shoulder, e_shoulder))
        print(f"{name:32s} yaw {yaw:+.3f} expert {e_yaw:+.3f} error {yaw - e_yaw:+.3f} | "
              f"shoulder error {shoulder - e_shoulder:+.3f} | gripper at the end {end:.2f}")
    if len(rows) < 3:
        sys.exit("fewer than 3 episodes with an expert episode of the same task and seed")
    r = np.array(rows)
    yaw_error = r[:, 0] - r[:, 1]
    slope = np.polyfit(r[:, 1], r[:, 0], 1)[0]
    shoulder_rms = np.sqrt(((r[:, 2] - r[:, 3]) ** 2).mean())
    print(f"n={len(r)} yaw error mean {yaw_error.mean():+.3f} rms {np.sqrt((yaw_error ** 2).mean()):.3f} "
          f"slope {slope:.2f}; shoulder rms {shoulder_rms:.3f}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
