"""Time a whole `dvm batch` command and when its output file reaches N results.

    python benchmarks/batch_timeline.py OUT.jsonl -- dvm batch --pairs P -o OUT.jsonl

Start-up included (the command is a fresh process, as a user runs it). Prints the
seconds at which the output held 1, 10, 30, 60, 90, 110 and 120 results (those it
reached), and at which the command exited. OUT is removed first, so the command
starts from nothing; its own output is discarded.
"""

from __future__ import annotations

import argparse
import subprocess
import time
from pathlib import Path

MARKS = (1, 10, 30, 60, 90, 110, 120)


def _lines(path: Path) -> int:
    try:
        with open(path, "rb") as fh:
            return sum(1 for _ in fh)
    except FileNotFoundError:
        return 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("output", type=Path, help="the output file the command writes")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="the command, after --")
    args = ap.parse_args()
    cmd = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not cmd:
        ap.error("give the command after --")
    args.output.unlink(missing_ok=True)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    reached, last = {}, 0
    while proc.poll() is None:
        n = _lines(args.output)
        for k in MARKS:
            if last < k <= n:
                reached[k] = time.perf_counter() - t0
        last = n
        time.sleep(0.02)
    wall = time.perf_counter() - t0
    marks = ", ".join(f"{k}: {v:.2f} s" for k, v in reached.items())
    print(f"results reached {marks}; exit {proc.returncode} at {wall:.2f} s ({_lines(args.output)} results)")


if __name__ == "__main__":
    main()
