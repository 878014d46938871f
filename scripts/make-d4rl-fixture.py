#!/usr/bin/env python3
"""Writes Hopper-shaped (obs 11, action 3) datasets with the writers the field uses.

    make-d4rl-fixture.py d4rl   OUT.hdf5  [--rows N] [--seed S] [options]
    make-d4rl-fixture.py npz    OUT.npz   [--rows N] ...
    make-d4rl-fixture.py minari OUT_DIR   [--rows N] ...      (the `minari` package)

D4RL layout (h5py, as D4RL's `-v2` files): float32 `observations`, `actions`,
`next_observations`, `rewards`; bool `terminals`, `timeouts`; plus `infos/qpos`,
`infos/qvel` (imported as the state columns) and `metadata/algorithm`, which an importer should report as ignored;
--gzip stores the arrays chunked and gzip-compressed.
Episodes end by a terminal (the hopper falls, probability --p-terminal per step) or by
the 1000-step time limit (a timeout). Inside an episode next_observations[i] equals
observations[i + 1]; at episode ends it is a fresh value. Every float is float32, so
float64 writers (Minari) hold exactly float32-representable values.

Options that break the file the way real ones are broken (for `dataset validate`):
--both-flags K (K rows with terminal and timeout, d3rlpy #463), --bad-next K (K rows
whose next_observations disagree with the next row, D4RL #86), --no-timeouts (drop the
key) and --zero-timeouts (keep it, all False: D4RL #162), --no-next-observations. Used by the tests with small --rows and by
scripts/bench-import.sh with 1,000,000.
"""

import argparse
import os
import shutil
import sys
import tempfile

import numpy as np

TIME_LIMIT = 1000  # Gym's max_episode_steps for Hopper-v3 (D4RL's hopper-*-v2)


def make(rows, seed, p_terminal):
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((rows, 11), dtype=np.float32)
    act = rng.uniform(-1, 1, (rows, 3)).astype(np.float32)
    rew = rng.uniform(-1, 4, rows).astype(np.float32)
    term = np.zeros(rows, dtype=bool)
    tout = np.zeros(rows, dtype=bool)
    step = 0
    falls = rng.random(rows) < p_terminal
    for i in range(rows):
        step += 1
        if falls[i]:
            term[i] = True
            step = 0
        elif step == TIME_LIMIT:
            tout[i] = True
            step = 0
    ends = term | tout
    nxt = np.empty_like(obs)
    nxt[:-1] = obs[1:]
    fresh = rng.standard_normal((rows, 11), dtype=np.float32)
    nxt[ends] = fresh[ends]
    nxt[-1] = fresh[-1]
    return dict(observations=obs, actions=act, rewards=rew, terminals=term, timeouts=tout,
                next_observations=nxt)


def break_it(d, args, rng):
    rows = len(d["rewards"])
    inside = np.flatnonzero(~(d["terminals"] | d["timeouts"])[:-1])
    if args.both_flags:
        picks = np.sort(rng.choice(np.flatnonzero(d["terminals"] | d["timeouts"]), args.both_flags, replace=False))
        d["terminals"][picks] = True
        d["timeouts"][picks] = True
    if args.bad_next:
        picks = np.sort(rng.choice(inside, args.bad_next, replace=False))
        d["next_observations"][picks] += np.float32(0.5)
    if args.zero_timeouts:
        d["timeouts"][:] = False
    if args.no_timeouts:
        del d["timeouts"]
    if args.no_next_observations:
        del d["next_observations"]
    assert rows == len(d["observations"])


def state(d, seed):
    """The `infos/qpos`, `infos/qvel` arrays both the D4RL and the npz fixture carry."""
    rng = np.random.default_rng(seed + 1)
    rows = len(d["rewards"])
    qpos = rng.standard_normal((rows, 6)).astype(np.float32)
    qvel = rng.standard_normal((rows, 6)).astype(np.float32)
    return {"infos/qpos": qpos, "infos/qvel": qvel}


def write_d4rl(d, out, seed, gzip):
    import h5py
    opts = dict(compression="gzip", chunks=True) if gzip else {}
    with h5py.File(out, "w") as f:
        for k, v in d.items():
            f.create_dataset(k, data=v, **opts)
        for k, v in state(d, seed).items():
            f.create_dataset(k, data=v)
        f.create_dataset("metadata/algorithm", data="SAC")


def write_minari(d, out):
    os.environ.setdefault("PYTHONWARNINGS", "ignore")
    import warnings
    warnings.simplefilter("ignore")
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    ends = np.flatnonzero(d["terminals"] | d["timeouts"])
    starts = np.concatenate([[0], ends + 1])
    stops = np.concatenate([ends + 1, [len(d["rewards"])]])
    buffers = []
    for e, (a, b) in enumerate(zip(starts, stops)):
        if b <= a:
            continue
        obs = np.concatenate([d["observations"][a:b], d["next_observations"][b - 1:b]]).astype(np.float64)
        buffers.append(EpisodeBuffer(
            id=len(buffers), observations=obs, actions=d["actions"][a:b],
            rewards=d["rewards"][a:b].astype(np.float64), terminations=d["terminals"][a:b],
            truncations=d["timeouts"][a:b], infos={"qpos": np.zeros((b - a + 1, 6))}))
    root = tempfile.mkdtemp(prefix=".minari-", dir=os.path.dirname(os.path.abspath(out)))
    os.environ["MINARI_DATASETS_PATH"] = root
    minari.create_dataset_from_buffers(
        "o2o/hopper-fixture-v0", buffers,
        observation_space=gym.spaces.Box(-np.inf, np.inf, (11,), np.float64),
        action_space=gym.spaces.Box(-1, 1, (3,), np.float32),
        algorithm_name="fixture", author="o2o-audit", author_email="none@example.invalid",
        code_permalink="scripts/make-d4rl-fixture.py", description="Hopper-shaped fixture",
        ref_min_score=-20.272305, ref_max_score=3234.3)
    if os.path.exists(out):
        shutil.rmtree(out)
    shutil.move(os.path.join(root, "o2o", "hopper-fixture-v0"), out)
    shutil.rmtree(root)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("format", choices=["d4rl", "npz", "minari"])
    p.add_argument("out")
    p.add_argument("--rows", type=int, default=3000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--p-terminal", type=float, default=0.002)
    p.add_argument("--both-flags", type=int, default=0)
    p.add_argument("--bad-next", type=int, default=0)
    p.add_argument("--no-timeouts", action="store_true")
    p.add_argument("--zero-timeouts", action="store_true")
    p.add_argument("--no-next-observations", action="store_true")
    p.add_argument("--gzip", action="store_true", help="chunked, gzip-compressed D4RL arrays")
    args = p.parse_args()
    d = make(args.rows, args.seed, args.p_terminal)
    break_it(d, args, np.random.default_rng(args.seed + 2))
    if args.format == "d4rl":
        write_d4rl(d, args.out, args.seed, args.gzip)
    elif args.format == "npz":
        np.savez_compressed(args.out, **d, **state(d, args.seed))
    else:
        if args.no_timeouts or args.zero_timeouts or args.no_next_observations or args.bad_next:
            sys.exit("minari fixtures keep timeouts and consistent next observations")
        write_minari(d, args.out)


if __name__ == "__main__":
    main()
