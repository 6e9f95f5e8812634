"""How far each evaluation init state lies from the demos' first states.

For a task whose policy fails on some init states: are those states outside what the
demos cover? Per evaluation state, the distance of the objects of interest (xy) to the
nearest demo start, the largest per-joint z-score of the arm against the demos' starts,
and the end-effector's offset from the demos' mean start:

    python benchmarks/init_state_coverage.py --suite libero_object --task 0 \\
        --demos data/demos_noise/libero_object/pick_up_the_alphabet_soup_and_place_it_in_the_basket_demo.hdf5
"""

from __future__ import annotations

import argparse

import h5py
import numpy as np

from t2s.envs.libero_env import make_env
from t2s.envs.suites import evaluation_init_states


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", required=True)
    parser.add_argument("--task", type=int, required=True)
    parser.add_argument("--demos", required=True, help="the task's demo HDF5 file")
    parser.add_argument("--states", type=int, default=20, help="evaluation init states 0..N-1")
    args = parser.parse_args()
    env = make_env(args.suite, args.task, cameras=False)
    raw = env.raw
    objects = list(raw.obj_of_interest)

    def describe(state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        env.set_state(state)
        placement = np.concatenate([raw.sim.data.body_xpos[raw.obj_body_id[n]][:2] for n in objects])
        return placement, raw.sim.data.qpos[:7].copy(), raw.sim.data.site_xpos[raw.robots[0].eef_site_id].copy()

    with h5py.File(args.demos, "r") as f:
        demos = [describe(f["data"][k]["states"][0]) for k in sorted(f["data"])]
    placements, joints, eefs = (np.stack(x) for x in zip(*demos))
    print(f"{len(demos)} demos; objects of interest: {', '.join(objects)}")
    print("state  placement to nearest demo (m)  joint |z| max  eef - demos' mean (m)")
    for i, state in enumerate(evaluation_init_states(args.suite, args.task)[:args.states]):
        placement, q, eef = describe(state)
        nearest = np.linalg.norm(placements - placement, axis=1).min()
        z = np.abs((q - joints.mean(0)) / joints.std(0)).max()
        print(f"{i:5d}  {nearest:29.3f}  {z:13.1f}  {np.round(eef - eefs.mean(0), 3)}")
    env.close()


if __name__ == "__main__":
    main()
