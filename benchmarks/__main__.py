"""Run the benchmarks and write one JSON file: ``python -m benchmarks --out results.json``."""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

from benchmarks import generate_bench, render_bench, reuse_bench, stream_bench, train_bench

BENCHMARKS = {"render": render_bench.run, "generate": generate_bench.run, "train": train_bench.run,
              "stream": stream_bench.run, "reuse": reuse_bench.run}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results.json"))
    ap.add_argument("--only", choices=sorted(BENCHMARKS), action="append", help="run only these (repeatable)")
    args = ap.parse_args(argv)
    results = {"python": sys.version.split()[0], "machine": platform.machine(), "started": time.time()}
    for name in args.only or BENCHMARKS:
        print(f"[bench] {name} ...", flush=True)
        results[name] = BENCHMARKS[name]()
        print(json.dumps(results[name], indent=2), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(results, indent=2))
    tmp.replace(args.out)
    print(f"[bench] wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
