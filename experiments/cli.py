"""The ``dcmotor`` command line (thin: parses arguments and calls into ``experiments``)."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="dcmotor", description="DC-motor PID gain-scheduling testbed")
    sub = ap.add_subparsers(dest="command", required=True)
    rp = sub.add_parser("reproduce", help="the paper's three trials: tables, figures and results.json")
    rp.add_argument("--out", default="results", help="output folder (default: results/)")
    rp.add_argument("--preset", default="paper", choices=["paper", "realistic"])
    pf = sub.add_parser("perf", help="simulator speed and memory benchmark")
    pf.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    if args.command == "reproduce":
        from experiments.reproduce import run

        run(args.out, args.preset)
    elif args.command == "perf":
        from experiments.perf import main as perf_main

        perf_main(["--quick"] if args.quick else [])
    return 0


if __name__ == "__main__":
    sys.exit(main())
