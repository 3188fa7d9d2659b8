"""A stand-in trainer for the experiment-runner tests: its behaviour is chosen by its arguments.

``--mode ok`` writes metrics; ``--mode raise`` always raises; ``--mode raise-once`` / ``--mode die-once``
raise / kill its own process (as a crashed worker would) on the first try and succeed on the next.
"""

import argparse
import os
import signal
from pathlib import Path

from trainers.rundir import RunDir


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--mode", default="ok")
    p.add_argument("--value", type=float, default=1.0)
    p.add_argument("--out")
    p.add_argument("--resume")
    p.add_argument("--overwrite", action="store_true")
    args = p.parse_args(argv)
    out = Path(args.out or args.resume)
    tries = out / "tries.txt"
    count = int(tries.read_text()) + 1 if tries.exists() else 1
    tries.write_text(str(count))
    if args.mode == "raise" or (args.mode == "raise-once" and count == 1):
        raise RuntimeError(f"planned failure on try {count}")
    if args.mode == "die-once" and count == 1:
        os.kill(os.getpid(), signal.SIGKILL)
    metrics = {"value": args.value, "tries": count, "niceness": os.nice(0)}
    RunDir(out).write_json("metrics.json", metrics)
    return metrics
