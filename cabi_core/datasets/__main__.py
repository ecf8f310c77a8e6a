"""``python -m cabi_core.datasets info TASK [--dataset-dir DIR | --file PATH]`` and ``list``.

``info`` prints one JSON object (id, path, source, transitions, terminals, timeouts, dims,
episodes, return and reward statistics). A missing or bad file exits with status 2 and the
clear error on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys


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
    args = parser.parse_args(argv)

    from cabi_core.datasets import DatasetError, describe, load_dataset
    from cabi_core.datasets.registry import all_specs

    if args.cmd == "list":
        for s in all_specs():
            print(json.dumps({
                "name": s.name, "d4rl_id": s.d4rl_id, "file_name": s.file_name, "env_id": s.env_id,
                "obs_dim": s.obs_dim, "act_dim": s.act_dim, "horizon": s.horizon,
                "ref_min": s.ref_min, "ref_max": s.ref_max, "rebuild": s.rebuild,
            }))
        return 0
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


if __name__ == "__main__":
    sys.exit(main())
