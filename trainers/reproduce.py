"""One command reproduces the paper: every experiment as units of trainer runs, then the report.

Run it::

    python -m trainers.reproduce                    # the paper's scale (hours on 2 CPU cores)
    python -m trainers.reproduce --quick            # every stage in a few minutes; not the paper's numbers
    python -m trainers.reproduce --scale medium --seeds 3 --out results/
    python -m trainers.reproduce --stages qtable sweep
    python -m trainers.reproduce --workers 2        # the units on a local Ray, two at a time (default: a core each)
    python -m trainers.reproduce --address auto     # on a running Ray cluster (run dirs on a path every node sees)

The stages, each a grid of units from :mod:`trainers.experiments` (one trainer run per unit, in
``OUT/<stage>/``): ``qtable``, tabular Q-learning with no filter, the (extended) Kalman filter and the
particle filter (paper Tables 1-2, Figs. 1-6); ``sweep``, its greedy success against observation noise;
``neat``, NEAT without a filter, with the per-radar filter and with the pose filter over noise levels, each
arm's seeds side by side in one unit, winners re-tested at higher noise (paper Figs. 7-10); ``dqn``,
TorchRL's DQN with the filter in the transform stack. The scales (seeds and flags per stage) are
``configs/reproduce.yaml``.

A unit that finished is reused and one with a checkpoint resumed, so an interrupted reproduction continues
where it stopped; only runs the unit itself made (``unit.json`` in its directory records its flags) are reused or
resumed, so a scale never reuses another's runs, and one ``OUT`` holds one scale. ``OUT/units.json`` records
every unit and how it went; the report (:mod:`trainers.report`: ``OUT/REPORT.md``, ``OUT/report.json``,
``OUT/figures/``) is rebuilt from the saved runs every time.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from pathlib import Path

import configs
from trainers import cli, experiments, report
from trainers.rundir import RunError, read_json, write_json

PROG = "python -m trainers.reproduce"


def load_scales() -> tuple[list[str], dict]:
    cfg = configs.load("reproduce")
    return cfg["stages"], cfg["scales"]


def stage_units(stage: str, out: Path, settings: dict, seeds: list[int] | None) -> list:
    """The units of one stage at one scale (``settings``: its ``filters``, ``flags`` and, for NEAT, ``levels``)."""
    flags, filters, folder = experiments.flag_words(settings.get("flags") or {}), settings.get("filters"), out / stage
    if stage == "qtable":
        units = experiments.qtable_compare_units(folder, seeds, filters, flags)
    elif stage == "sweep":
        units = experiments.qtable_sweep_units(folder, seeds, filters, flags)
    elif stage == "neat":
        units = experiments.neat_sweep_units(folder, seeds, settings.get("levels"), filters, flags,
                                             settings.get("cars"), settings.get("tracks"))
    else:
        units = experiments.dqn_compare_units(folder, seeds, filters, flags)
    for u in units:
        u.meta["stage"] = stage
    return units


def build_parser(stages: list[str], scales: dict) -> cli.OneLineParser:
    shown = [name for name, s in scales.items() if not s.get("hidden")]
    p = cli.OneLineParser(prog=PROG, description="Run every experiment of the paper and write OUT/REPORT.md: the "
                          "tables beside the paper's numbers, the figures, a computed verdict per claim, machine, "
                          "versions and wall times. Finished units in OUT are reused, interrupted ones resumed.")
    p.add_argument("--quick", action="store_true", help="every stage in a few minutes (--scale quick)")
    p.add_argument("--scale", choices=list(scales), metavar="{" + ",".join(shown) + "}",
                   default=argparse.SUPPRESS,
                   help="; ".join(f"{n}: {scales[n]['description']}" for n in shown) + " (default: paper)")
    p.add_argument("--seeds", type=cli.positive_int, default=argparse.SUPPRESS,
                   help="seeds per stage (default: the scale's)")
    p.add_argument("--seed", type=cli.seed_int, default=0, help="first seed")
    p.add_argument("--stages", nargs="+", choices=stages, default=list(stages), help="stages to run")
    p.add_argument("--workers", type=cli.non_negative_int, default=os.cpu_count() or 1,
                   help="units at once on a local Ray, one CPU and one torch thread each (0: one after another "
                        "in this process, without Ray)")
    p.add_argument("--address", default=argparse.SUPPRESS,
                   help="a Ray cluster to run the units on: auto or ray://HOST:PORT (default: none, a local Ray of "
                        "--workers)")
    p.add_argument("--out", default="results", help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--rerun-mismatched", action="store_true",
                   help="run again, from scratch, the units whose directory in OUT holds runs made with other flags "
                        "(another scale); without it such a unit stops the reproduction before anything runs")
    p.add_argument("--record-only", action="store_true",
                   help="run nothing: record which units have finished in OUT and write the report of those")
    return p


def ran_s(record: dict) -> float | None:
    """The wall time of the run that made a unit's results, from its record in ``units.json``: this invocation's
    time if it ran the unit, else the time an earlier invocation recorded (``None``: never recorded)."""
    if record.get("status") == "done":
        return record.get("wall_s")
    return record.get("ran_s") if record.get("status") in ("reused", "earlier") else None


def main(argv: list[str] | None = None) -> Path:
    argv = sys.argv[1:] if argv is None else list(argv)
    stages, scales = load_scales()
    args = build_parser(stages, scales).parse_args(argv)
    asked = getattr(args, "scale", None)  # not set: paper, or quick with --quick
    if args.quick and asked not in (None, "quick"):
        cli.fail(PROG, f"--quick conflicts with --scale {asked}")
    scale = "quick" if args.quick else asked or "paper"
    address = getattr(args, "address", None)
    out = cli.writable_dir(Path(args.out), PROG)
    units = []
    for stage in args.stages:
        settings = scales[scale][stage]
        count = getattr(args, "seeds", None) or settings.get("seeds")
        seeds = None if count is None else list(range(args.seed, args.seed + count))
        units += stage_units(stage, out, settings, seeds)
    print(f"[reproduce] scale {scale}: {len(units)} units in stages {' '.join(args.stages)} -> {out}", flush=True)
    try:  # the stages not run now keep what an earlier invocation recorded
        plan = read_json(out / "units.json") if (out / "units.json").is_file() else {"units": []}
        earlier = [r | {"scale": r.get("scale", plan.get("scale"))} for r in plan["units"]]
        kept = [r | {"status": "earlier"} for r in earlier if r["meta"].get("stage") not in args.stages]
    except (RunError, KeyError, TypeError, AttributeError) as exc:
        cli.fail(PROG, f"{out / 'units.json'}: not a reproduction's record ({type(exc).__name__}: {exc}); move it "
                       "away or use another --out")
    other = sorted({(r["meta"].get("stage"), r["scale"]) for r in kept if r["scale"] != scale})
    if other:  # one report never mixes scales
        cli.fail(PROG, f"--out {out} holds stage {other[0][0]} at scale {other[0][1]!r}, this invocation runs scale "
                       f"{scale!r}: run every stage at one scale in one --out (or use another --out)")
    if not args.rerun_mismatched:  # before anything is written
        try:
            experiments.refuse_mismatched(units)
        except ValueError as exc:
            cli.fail(PROG, exc)
    records = {u.name: {"name": u.name, "trainer": u.trainer, "out": str(u.out.relative_to(out)), "meta": u.meta,
                        "seeds": u.seeds, "scale": scale, "status": "pending", "error": None, "wall_s": None,
                        "ran_s": None} for u in units}
    ran_before = {r["name"]: ran_s(r) for r in earlier}
    how = (None if args.record_only else f"on the Ray cluster at {address}" if address
           else f"on a local Ray with {args.workers} workers" if args.workers else "one after another in one process")
    start = time.perf_counter()

    def record(unit=None, result=None) -> None:  # after every unit: an interrupted run leaves its record behind
        if unit is not None:
            rec = records[unit.name]
            rec.update({k: result[k] for k in ("status", "error", "wall_s")}, ran_s=ran_before.get(unit.name))
            rec["ran_s"] = ran_s(rec)
        write_json(out / "units.json", {"scale": scale, "command": " ".join([PROG, *argv]),
                                        "units": [*records.values(), *kept],
                                        "invocation": {"how": how, "wall_s": time.perf_counter() - start}})

    record()
    if args.record_only:
        results = {}
        for u in units:
            mine = experiments.finished(u) and experiments.mismatch(u) is None
            results[u.name] = {"status": "reused" if mine else "pending", "error": None, "wall_s": 0.0}
            record(u, results[u.name])
    else:
        try:
            results = experiments.run_units(units, workers=args.workers, address=address, progress=not args.quiet,
                                            on_result=record, rerun_mismatched=args.rerun_mismatched)
        except ValueError as exc:
            cli.fail(PROG, exc)
        except KeyboardInterrupt:  # units.json holds what finished; the same command continues from there
            raise cli.Interrupted(f"stopped; {out / 'units.json'} records the units that finished; continue with: "
                                  f"{PROG} {shlex.join(argv)}") from None
    record()
    counts = {s: sum(r["status"] == s for r in results.values()) for s in ("done", "reused", "failed", "pending")}
    print("[reproduce] units: " + ", ".join(f"{n} {s}" for s, n in counts.items()), flush=True)
    for name, r in results.items():
        if r["status"] == "failed":
            print(f"[reproduce] {name} failed: {r['error']}", flush=True)
    path = report.write(out)
    print(f"[reproduce] {path} ({time.perf_counter() - start:.1f} s)", flush=True)
    return path


if __name__ == "__main__":
    cli.entry(main, PROG)
