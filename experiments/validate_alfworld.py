"""Plays every filtered ALFWorld game (and generated ones) in the twin and the real engine, step by step.

    ALFWORLD_DATA=/path/to/alfworld python experiments/validate_alfworld.py [--generated 50] [--n-random 40]

For each game of `$ALFWORLD_DATA/json_2.1.1/{valid_seen,valid_train}` that ALFWorld's filter keeps (no `movable`,
no `Sliced`, `solvable` true), plus `--generated` procedurally generated games: the twin's privileged expert as a
walkthrough, then random admissible and invalid commands; observation, admissible set, won and done compared after
every command. Needs the `conformance` extra. Prints the divergence count (last line: `divergences: <n>`).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=os.environ.get("ALFWORLD_DATA"))
    ap.add_argument("--splits", default="valid_seen,valid_train")
    ap.add_argument("--generated", type=int, default=50)
    ap.add_argument("--n-random", type=int, default=40)
    ap.add_argument("--limit", type=int, default=0, help="only the first N real games (0: all)")
    args = ap.parse_args(argv)
    if not args.data:
        sys.exit("set ALFWORLD_DATA (the folder holding json_2.1.1/) or pass --data")
    from emac_jax.envs.alfworld import AlfworldEnv, filtered_games, load_games
    from emac_jax.envs.alfworld.conformance import compare_game, divergence_summary, real_engine_available
    from emac_jax.envs.alfworld.expert import expert_walkthrough
    from emac_jax.envs.alfworld.generator import TASK_TYPES, write_game
    if not real_engine_available():
        sys.exit("the real engine is not importable: pip install 'emac_jax[conformance]'")

    paths = filtered_games(args.data, args.splits.split(","))
    if args.limit:
        paths = paths[: args.limit]
    n_real = len(paths)
    tmp = tempfile.mkdtemp(prefix="alfworld_gen_")
    paths += [write_game(tmp, 1000 + k, TASK_TYPES[k % len(TASK_TYPES)], paths[0]) for k in range(args.generated)]
    games = load_games(paths)
    env = AlfworldEnv(games, render=False)
    divs, n_steps, t0 = [], 0, time.time()
    for i, p in enumerate(paths):
        walk = expert_walkthrough(env, games, i)
        d, k = compare_game(env, games, i, walkthrough=walk, seed=i, n_random=args.n_random)
        divs += d
        n_steps += k
        if d or (i + 1) % 20 == 0:
            print(f"[{i + 1}/{len(paths)}] {n_steps} steps, {len(divs)} divergences, {time.time() - t0:.0f}s",
                  flush=True)
            if d:
                print(divergence_summary(d), flush=True)
    print(f"games: {n_real} real + {len(paths) - n_real} generated, steps compared: {n_steps}, "
          f"time: {time.time() - t0:.0f}s")
    print(f"divergences: {len(divs)}")
    return 0 if not divs else 1


if __name__ == "__main__":
    sys.exit(main())
