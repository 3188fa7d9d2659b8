"""Runs that share the machine: the Q-learning trainer's default thread rule against torch's own default.

    python -m benchmarks.threads                       # two pf runs of 5000 episodes (radar, 500 particles)
    python -m benchmarks.threads --episodes 2000 --filter none --skip-old

Every figure is the wall time of whole ``python -m trainers.qtable`` processes (start-up, training,
evaluation), started by this script with ``OMP_NUM_THREADS`` and ``MKL_NUM_THREADS`` removed from their
environment (so torch's default is every core this script may use) and a private temp dir (so their lock
files see only each other). Printed, each against its baseline measured here:

* two runs started together with the default (``threads: 0``) against the same two one after the other;
  target: together in no more total time (the default never oversubscribes the cores);
* one run alone with the default against one with today's explicit count (``--threads`` = torch's default),
  alternated A B B A ...; target: the default at most ``--tolerance`` slower (median of the paired ratios);
* (unless ``--skip-old``) the same two runs together with ``--threads`` = torch's default each: what a second
  run did to the first before the rule (threads spinning on cores the other run holds).

Timings need a machine that is otherwise idle; on a loaded one the figures say little.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def child_env(tmp: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    return env | {"TMPDIR": str(tmp)}


def start(tmp: Path, name: str, flags: list[str], threads: int) -> subprocess.Popen:
    argv = [sys.executable, "-m", "trainers.qtable", *flags, "--threads", str(threads), "--quiet", "--no-figures",
            "--overwrite", "--out", str(tmp / name)]
    return subprocess.Popen(argv, env=child_env(tmp), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def wait(proc: subprocess.Popen) -> None:
    _, err = proc.communicate()
    if proc.returncode != 0:
        raise SystemExit(f"a trainer run failed (exit {proc.returncode}): {err.strip().splitlines()[-1:]}")


def together(tmp: Path, flags: list[str], threads: int, runs: int, tag: str) -> float:
    """Wall seconds from starting ``runs`` runs at once to the last one's exit."""
    t0 = time.perf_counter()
    procs = [start(tmp, f"{tag}-{i}", [*flags, "--seed", str(i)], threads) for i in range(runs)]
    for p in procs:
        wait(p)
    return time.perf_counter() - t0


def one_after_another(tmp: Path, flags: list[str], threads: int, runs: int, tag: str) -> float:
    t0 = time.perf_counter()
    for i in range(runs):
        wait(start(tmp, f"{tag}-{i}", [*flags, "--seed", str(i)], threads))
    return time.perf_counter() - t0


def torch_default_threads(tmp: Path) -> int:
    """torch's own thread count in a child with this script's environment (what ``threads: 0`` used to mean)."""
    out = subprocess.run([sys.executable, "-c", "import torch; print(torch.get_num_threads())"], env=child_env(tmp),
                         capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--filter", default="pf", choices=("none", "pf", "kf"))
    ap.add_argument("--episodes", type=int, default=5000, help="training episodes per run")
    ap.add_argument("--num-particles", type=int, default=500)
    ap.add_argument("--eval-episodes", type=int, default=200, help="greedy evaluation episodes per run")
    ap.add_argument("--runs", type=int, default=2, help="runs started together")
    ap.add_argument("--pairs", type=int, default=2, help="A B pairs of single runs (default rule vs today's count)")
    ap.add_argument("--tolerance", type=float, default=0.05, help="allowed slow-down of a single run")
    ap.add_argument("--skip-old", action="store_true", help="skip the runs together at torch's default thread count")
    args = ap.parse_args(argv)
    if min(args.episodes, args.num_particles, args.eval_episodes, args.runs, args.pairs) <= 0:
        raise SystemExit("--episodes, --num-particles, --eval-episodes, --runs and --pairs must be positive")
    flags = ["--filter", args.filter, "--episodes", str(args.episodes), "--num-particles", str(args.num_particles),
             "--eval-episodes", str(args.eval_episodes)]
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    with tempfile.TemporaryDirectory(prefix="torchpf-threads-") as name:
        tmp = Path(name)
        old = torch_default_threads(tmp)
        print(f"trainers.qtable --filter {args.filter} --episodes {args.episodes} --num-particles "
              f"{args.num_particles}: {cores} cores, torch's default {old} threads, load average {load:.2f}")
        seq = one_after_another(tmp, flags, 0, args.runs, "seq")
        tog = together(tmp, flags, 0, args.runs, "tog")
        ratios, singles = [], {"default": [], "old": []}
        for i in range(args.pairs):
            order = (("default", 0), ("old", old)) if i % 2 == 0 else (("old", old), ("default", 0))
            times = {}
            for label, threads in order:
                times[label] = one_after_another(tmp, flags, threads, 1, f"single-{label}")
                singles[label].append(times[label])
            ratios.append(times["default"] / times["old"])
        old_tog = None if args.skip_old else together(tmp, flags, old, args.runs, "old-tog")
    rows = [(f"{args.runs} runs one after the other, default rule", seq),
            (f"{args.runs} runs together, default rule", tog)]
    if old_tog is not None:
        rows.append((f"{args.runs} runs together, --threads {old} each (torch's default)", old_tog))
    rows += [(f"one run, default rule (median of {args.pairs})", statistics.median(singles["default"])),
             (f"one run, --threads {old} (median of {args.pairs})", statistics.median(singles["old"]))]
    print(f"{'configuration':60s} {'wall s':>8s}")
    for label, secs in rows:
        print(f"{label:60s} {secs:8.1f}")
    ratio = statistics.median(ratios)
    print(f"together / one after the other: {tog / seq:.2f}, target <= 1.00: {'met' if tog <= seq else 'not met'}")
    print(f"one run, default / --threads {old}: {ratio:.3f} (paired median), target <= {1 + args.tolerance:.2f}: "
          f"{'met' if ratio <= 1 + args.tolerance else 'not met'}")
    if not load < 0.5:
        print(f"the machine was not idle at the start (load average {load:.2f}): these timings are noisy")
    return {"one_after_another": seq, "together": tog, "old_together": old_tog, "single_ratio": ratio}


if __name__ == "__main__":
    main()
