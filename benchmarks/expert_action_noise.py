"""How much DART's action noise moves the scripted expert off its path, and what it costs.

For each noise std (action units, on the arm's six dims; see ``t2s demos generate
--action-noise``) and each seed: does the expert still succeed, how much longer is the
episode, and how far does the grip site stray from the noise-free path of the same
placement (distance of each visited point to the nearest point of the clean path)? The
std to choose is one whose demos still succeed and stray about as far as a cloned policy
does before it fails (≈ 1 cm at the grasp on libero_object 0):

    python benchmarks/expert_action_noise.py --suite libero_object --task 0 --stds 0.05 0.1 0.2
"""

from __future__ import annotations

import argparse

import numpy as np

from t2s.envs.experts import rollout_expert
from t2s.envs.experts.scene import Scene
from t2s.envs.libero_env import make_env
from t2s.seeding import demo_attempt_seed


def grip_path(env, states: np.ndarray) -> np.ndarray:
    scene = Scene(env)
    path = []
    for state in states:
        env.set_state(state)
        path.append(scene.grip_pos().copy())
    return np.array(path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", required=True)
    parser.add_argument("--task", type=int, required=True)
    parser.add_argument("--stds", type=float, nargs="+", default=[0.05, 0.1, 0.2])
    parser.add_argument("--seeds", type=int, default=6, help="episodes per std (dataset seed 0's attempts 0..N-1)")
    args = parser.parse_args()
    print("| std | success | length vs clean | mean stray (mm) | max stray (mm) |")
    print("|---|---|---|---|---|")
    with make_env(args.suite, args.task, cameras=False) as env:
        clean = [rollout_expert(env, seed=demo_attempt_seed(0, args.task, k)) for k in range(args.seeds)]
        clean_paths = [grip_path(env, ep.states) for ep in clean]
        for std in args.stds:
            wins, ratios, means, maxes = 0, [], [], []
            for k, (ref, ref_path) in enumerate(zip(clean, clean_paths)):
                ep = rollout_expert(env, seed=demo_attempt_seed(0, args.task, k), action_noise=std)
                stray = np.linalg.norm(grip_path(env, ep.states)[:, None] - ref_path[None], axis=2).min(axis=1)
                wins += ep.success
                ratios.append(ep.num_steps / ref.num_steps)
                means.append(stray.mean())
                maxes.append(stray.max())
            print(f"| {std:g} | {wins}/{args.seeds} | {np.median(ratios):.2f}× (median) "
                  f"| {1000 * np.median(means):.1f} | {1000 * np.median(maxes):.1f} |", flush=True)


if __name__ == "__main__":
    main()
