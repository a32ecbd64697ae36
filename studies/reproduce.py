"""``make reproduce``: run every study that exists and say which ones do not exist yet.

Each study is a package ``studies.<name>`` with a ``main(argv)``; studies not yet written are listed
by name so that a reader never mistakes a partial run for a full one.
"""

import argparse
import importlib
import sys
import time

PLANNED = ["kalman", "fiber_fitting", "snake", "tradeoff", "extremes"]


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m studies.reproduce")
    parser.add_argument("--quick", action="store_true", help="small sizes, written outside results/")
    parser.add_argument("--bench", action="store_true", help="run the performance benchmark instead")
    args = parser.parse_args(argv)
    names = ["performance"] if args.bench else PLANNED
    ran, missing, failed = [], [], []
    for name in names:
        try:
            module = importlib.import_module(f"studies.{name}")
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith(f"studies.{name}"):
                missing.append(name)
                continue
            raise
        start = time.perf_counter()
        code = module.main(["--quick"] if args.quick else [])
        (ran if code == 0 else failed).append((name, time.perf_counter() - start))
    for name, seconds in ran:
        print(f"ran {name} in {seconds:.1f} s")
    for name, _ in failed:
        print(f"FAILED {name}")
    if missing:
        print("not implemented yet (no study package): " + ", ".join(missing))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
