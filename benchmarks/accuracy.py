"""Speed against error: the accuracy sweep of the CS184 scenes, written to docs/accuracy.{md,json,png}.

Run: ``python benchmarks/accuracy.py [--scenes pinned2 ...] [--substeps 5,10,...] [--jobs 2] [--out docs]``; the
options are those of ``warpcloth bench accuracy`` (see ``--help``), which runs the same code
(:mod:`warpcloth.apps.accuracy.sweep` and :mod:`warpcloth.apps.accuracy.report`). The default sweep is long on one
CPU core (docs/benchmarks.md gives its time): the float64 reference at 960 substeps per frame dominates it.
"""

from __future__ import annotations

import argparse
import sys

import warp as wp

from warpcloth.apps.accuracy.cli import add_bench_arguments


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="benchmarks/accuracy.py", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="bench", required=False)
    add_bench_arguments(sub)
    args = parser.parse_args(["accuracy", *(sys.argv[1:] if argv is None else argv)])
    wp.config.quiet = True
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
