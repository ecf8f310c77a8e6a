"""``python -m cabi_core.datasets info TASK [--dataset-dir DIR | --file PATH]`` and ``list``.

``info`` prints one JSON object (id, path, source, transitions, terminals, timeouts, dims,
episodes, return and reward statistics). A missing or bad file exits with status 2 and the
clear error on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys

from cabi_core.datasets import DatasetError, describe, get_spec, load_dataset
from cabi_core.datasets.d4rl import read_d4rl_file
from cabi_core.datasets.locate import locate
from cabi_core.datasets.registry import all_specs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cabi_core.datasets")
    sub = parser.add_subparsers(dest="cmd", required=True)
    info = sub.add_parser("info", help="summarise one dataset as JSON")
    info.add_argument("name", help="dataset name (hopper-medium) or D4RL id (hopper-medium-v0)")
    where = info.add_mutually_exclusive_group()
    where.add_argument("--dataset-dir", help="directory holding the HDF5 file")
    where.add_argument("--file", help="explicit path of the HDF5 file")
    info.add_argument("--no-download", action="store_true", help="never try D4RL's URL")
    info.add_argument("--indent", type=int, default=1)
    sub.add_parser("list", help="list the registry as JSON lines")
    rep = sub.add_parser("replay", help="replay an Adroit file's actions from its recorded states")
    rep.add_argument("name", help="e.g. door-human")
    rwhere = rep.add_mutually_exclusive_group()
    rwhere.add_argument("--dataset-dir")
    rwhere.add_argument("--file")
    rep.add_argument("--max-demos", type=int)
    args = parser.parse_args(argv)

    if args.cmd == "list":
        for s in all_specs():
            print(
                json.dumps(
                    {
                        "name": s.name,
                        "d4rl_id": s.d4rl_id,
                        "file_name": s.file_name,
                        "env_id": s.env_id,
                        "obs_dim": s.obs_dim,
                        "act_dim": s.act_dim,
                        "horizon": s.horizon,
                        "ref_min": s.ref_min,
                        "ref_max": s.ref_max,
                        "rebuild": s.rebuild,
                    }
                )
            )
        return 0
    if args.cmd == "replay":
        return _replay(args)
    try:
        ds = load_dataset(
            args.name,
            dataset_dir=args.dataset_dir,
            file=args.file,
            download=False if args.no_download else None,
        )
    except (DatasetError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(describe(ds), indent=args.indent or None))
    return 0


def _replay(args) -> int:
    # why: gymnasium-robotics and MuJoCo only for --replay
    from cabi_core.envs.adroit import replay_demos

    try:
        spec = get_spec(args.name)
        if spec.domain != "adroit":
            raise ValueError(f"replay is for Adroit datasets, not {spec.name}")
        hit = locate(spec, file=args.file, dataset_dir=args.dataset_dir, download=False)
        res = replay_demos(read_d4rl_file(hit.path), spec.task, max_demos=args.max_demos)
    except (DatasetError, ValueError, NotImplementedError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(
        json.dumps(
            {
                "id": spec.d4rl_id,
                "path": str(hit.path),
                "demos": len(res.file_returns),
                "file_returns": [round(float(x), 2) for x in res.file_returns],
                "open_loop_returns": [round(float(x), 2) for x in res.replay_returns],
                "one_step_returns": [round(float(x), 2) for x in res.onestep_returns],
                "mean_file": float(res.file_returns.mean()),
                "mean_open_loop": float(res.replay_returns.mean()),
                "mean_one_step": float(res.onestep_returns.mean()),
                "one_step_max_abs_reward_error": res.onestep_max_abs_error,
            },
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
