"""NEAT on the car task, the whole population evaluated as one batched env (paper: NEAT section).

neat-python 2.0 does the evolution as it is (``Population``, speciation, reproduction, stagnation,
reporters); only the evaluation is ours (:mod:`trainers.neat_batch`): every generation the genomes are
compiled by :class:`~trainers.feed_forward.BatchedFeedForwardNetwork` and the population drives at once in
ONE ``envs.car.CarEnv`` of batch ``P * K`` (``K`` episodes per genome, each with its own noise draws), raw
or through ``TransformedEnv(env, ParticleFilterTransform())``. A genome's fitness is its mean return.

    python -m trainers.neat --filter none --angle-noise 20 --distance-noise 50
    python -m trainers.neat --filter pf --pf-model pose --track oval --out runs/neat-pf --seed 1
    python -m trainers.neat --filter pf --seeds 1 2 3 --out runs/neat-pf   # runs/neat-pf/seed-1/ ... seed-3/
    python -m trainers.neat --resume runs/neat-pf      # continue an interrupted run (or extend it)

Several seeds (``--seeds``) evolve side by side: one neat-python population each, all their genomes
evaluated in one env of ``seeds x P x K`` cars; ``OUT/seed-<k>/`` holds the run that ``--seed k`` alone
gives (see :mod:`trainers.neat_batch` for the noise draws of each seed's cars).

Defaults: ``configs/neat.yaml``, the neat-python file it names (``configs/neat.ini``) and the task config
``configs/car.yaml``. The sweep over noise levels and filters is ``trainers.experiments.neat_sweep``.
Choices where the paper is silent:

* :class:`~trainers.neat_state.BoundedSpeciesSet` guards neat-python 2.0's crash when there are more
  species than ``pop_size // max(elitism, min_species_size)`` (it merges the smallest into the nearest).
* Every generation the env and the filter are re-seeded from a seed drawn from the run's own
  ``torch.Generator`` (seeded by ``--seed``); checkpoints keep its state with every other RNG.
* Inputs are the 5 readings (raw or filtered) divided by ``radar.input_scale``; the action is the argmax.
* The winner (neat's best genome) drives ``retest_episodes`` episodes at the training noise and at the
  higher re-test noise, and one more episode for its trajectory.

Run directory: ``config.json``, ``neat.ini`` (the neat-python config used), ``checkpoint.pt`` (and
``checkpoint.prev.pt``; data only, after every generation), ``history.json`` (a row per generation),
``winner.json`` (the genome as data, its network), ``winner_trajectory.npy`` (``[T, 2]`` px),
``fitness.png``, ``trajectory.png``, and ``metrics.json`` last. A config file (``--config``, or the
``config.json`` resumed) is checked against :func:`config_schema`, its values used as values (never turned
into command-line words); the memory the run needs is checked before anything is written
(:func:`memory_needed`); each run directory (and the directory of several seeds' runs) is written by one
process, which holds its lock until ``metrics.json``; Ctrl-C ends a run with one line naming the last
checkpoint and the ``--resume`` command, exit code 130.
"""

from __future__ import annotations

import functools
import sys
import time
from pathlib import Path

import numpy as np
import torch

import configs
from envs.car_arms import car_env
from trainers import cli, neat_batch, neat_state, plots, rundir
from trainers.feed_forward import network_to_dict
from trainers.neat_batch import MUTABLE, SeedRun
from trainers.neat_state import load_config, read_ini
from trainers.rundir import CONFIG, METRICS, Float, Int, MapOf, Nullable, Record, RunDir, RunError, Str, validate

PROG = "python -m trainers.neat"
DTYPES = {"float64": torch.float64, "float32": torch.float32}
CAR = ("heading_noise", "speed_noise", "start_spread", "start_heading_spread", "filter_map_shift",
       "filter_map_blur")  # the car's settings that make it differ from the filters' model (all 0: the paper's car)
EXPERIMENT = ("neat_config", "filter", "pf_model", "track", "angle_noise", "distance_noise", "max_steps",
              "generations", "episodes_per_genome", "pop_size", "retest_angle_noise", "retest_distance_noise",
              "retest_episodes", "seed", "device", "dtype", *CAR, "radar_model")
MAX_GENERATIONS = configs.load("neat")["max_generations"]  # the paper's upper bound


def defaults() -> dict:
    """The flags' defaults: ``configs/neat.yaml`` and its task config."""
    d = {k: v for k, v in configs.load("neat").items() if k not in {"task", "max_generations", "sweep"}}
    task = configs.load(configs.load("neat")["task"])
    car = task["actuation"] | task["random_start"] | {f"filter_map_{k}": v for k, v in task["filter_map"].items()}
    return d | {"angle_noise": float(task["noise"]["angle_noise"]), "max_steps": int(task["car"]["max_steps"]),
                "distance_noise": float(task["noise"]["distance_noise"]), "pop_size": None} | {k: car[k] for k in CAR}


NEAT_SECTIONS = MapOf(MapOf(Str(r"[^\n\r]*", expected="a one-line string"), keys=r"[A-Za-z_][\w.]*"),
                      keys=r"[A-Za-z_][\w ]*")  # neat-python's ini as {section: {key: text}}, nothing to inject


def config_schema(saved: bool) -> Record:
    """What a config holds, each key as its flag accepts it (with the bounds ``main`` checks after parsing):
    a ``--config`` file any of the flags' keys (the experiment's and ``threads``); ``config.json`` (``saved``)
    every key of the experiment, the input scale and the neat-python sections it ran with."""
    bounds = {"generations": Int(1, MAX_GENERATIONS), "pop_size": Nullable(Int(2, cli.SEED_MAX))}
    keys = EXPERIMENT if saved else (*EXPERIMENT, "threads")
    schema = cli.parser_schema(build_parser(defaults()), keys, bounds, name="a config of python -m trainers.neat")
    if saved:
        schema.fields |= {"input_scale": Float(0, lo_open=True), "neat": NEAT_SECTIONS}
    return schema


def build_parser(d: dict) -> cli.OneLineParser:
    p = cli.OneLineParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--config", type=cli.yaml_file, help="YAML file of flag values (keys as in configs/neat.yaml)")
    p.add_argument("--neat-config", default=d["neat_config"], help="neat-python config: a name in configs/ or a path")
    p.add_argument("--filter", choices=["none", "oracle", "dead-reckoning", "pf", "kf"], default=d["filter"],
                   help="the net's inputs: raw readings, the true ones (the upper bound), dead reckoning from the "
                        "start (the pose filter without its measurement update), the particle filter of --pf-model, "
                        "or the per-radar Kalman filter")
    p.add_argument("--pf-model", choices=["radar", "pose", "learned"], default=d["pf_model"],
                   help="the particle filter's model: one filter per radar, the pose on the map, or one filter per "
                        "radar with the prediction of --radar-model")
    p.add_argument("--radar-model", default=d["radar_model"],
                   help="--pf-model learned: the model.pt that python -m trainers.radar_model wrote")
    p.add_argument("--track", default=d["track"], help="a built-in track name or a PNG map")
    p.add_argument("--angle-noise", type=cli.non_negative_float, default=d["angle_noise"], help="deg")
    p.add_argument("--distance-noise", type=cli.non_negative_float, default=d["distance_noise"], help="px")
    p.add_argument("--max-steps", type=cli.positive_int, default=d["max_steps"], help="per episode")
    p.add_argument("--heading-noise", type=cli.non_negative_float, default=d["heading_noise"],
                   help="deg per step on the car's heading, unseen by any filter")
    p.add_argument("--speed-noise", type=cli.non_negative_float, default=d["speed_noise"],
                   help="px per step on the distance the car moves, unseen by any filter")
    p.add_argument("--start-spread", type=cli.non_negative_float, default=d["start_spread"],
                   help="px, sigma of each episode's start x and y about the nominal start")
    p.add_argument("--start-heading-spread", type=cli.non_negative_float, default=d["start_heading_spread"],
                   help="deg, sigma of each episode's start heading")
    p.add_argument("--filter-map-shift", type=int, nargs=2, default=list(d["filter_map_shift"]),
                   metavar=("DX", "DY"), help="px: the pose filters' map is the track shifted by this")
    p.add_argument("--filter-map-blur", type=cli.non_negative_float, default=d["filter_map_blur"],
                   help="px: the pose filters' map is the track blurred by this")
    p.add_argument("--generations", type=cli.positive_int, default=d["generations"], help=f"at most {MAX_GENERATIONS}")
    p.add_argument("--episodes-per-genome", type=cli.positive_int, default=d["episodes_per_genome"],
                   help="a genome's fitness is its mean return over these")
    p.add_argument("--pop-size", type=cli.positive_int, default=d["pop_size"], help="None: [NEAT] pop_size")
    p.add_argument("--retest-angle-noise", type=cli.non_negative_float, default=d["retest_angle_noise"],
                   help="deg, the winner's re-test at higher noise")
    p.add_argument("--retest-distance-noise", type=cli.non_negative_float, default=d["retest_distance_noise"],
                   help="px")
    p.add_argument("--retest-episodes", type=cli.positive_int, default=d["retest_episodes"], help="per noise level")
    seeds = p.add_mutually_exclusive_group()
    seeds.add_argument("--seed", type=cli.seed_int, default=d["seed"], help="of every generator of the run")
    seeds.add_argument("--seeds", type=cli.seed_int, nargs="+", default=None,
                       help="several runs side by side in one batched env, each in OUT/seed-<k>/")
    p.add_argument("--device", type=cli.device_arg, default=d["device"], help="of the env, filter and networks")
    p.add_argument("--dtype", choices=sorted(DTYPES), default=d["dtype"], help="of the batched networks")
    p.add_argument("--threads", type=cli.thread_count, default=d["threads"],
                   help="torch CPU threads, at most the machine's CPU count (0: an even share of torch's default "
                        "among the runs on the machine)")
    p.add_argument("--out", type=Path, default=None,
                   help="run directory (default runs/neat-<filter>-s<seed>, or runs/neat-<filter>-seeds)")
    p.add_argument("--resume", type=Path, default=None, help="continue the run in this directory, as saved")
    p.add_argument("--overwrite", action="store_true", help="replace another run in --out")
    p.add_argument("--quiet", action="store_true", help="no line per generation")
    p.add_argument("--no-plots", action="store_true", help="no fitness.png and trajectory.png")
    return p


def neat_path(name: str) -> Path:
    """A bare name of a file in ``configs/`` is that file; anything else is a path."""
    shipped = configs.CONFIG_DIR / name
    return shipped if Path(name).name == name and shipped.is_file() else Path(name)


def seed_dirs(path: Path) -> dict[int, Path]:
    """The ``seed-<k>`` run directories in ``path`` (a run of several seeds), by seed."""
    dirs = {int(p.name[5:]): p for p in Path(path).glob("seed-*") if p.name[5:].isdigit() and p.is_dir()}
    return dict(sorted(dirs.items()))


def open_saved(path: Path) -> tuple[list[tuple[RunDir, dict]], bool]:
    """The saved run in ``path`` and its config (checked against :func:`config_schema`), or each seed's of a run
    of several seeds (whose configs may differ in the seed and the length alone); and whether it is a run of
    several seeds."""
    dirs = {} if (Path(path) / CONFIG).exists() else seed_dirs(path)
    if not dirs:
        return [RunDir.resume(path, config_schema(saved=True))], False
    saved = [RunDir.resume(p, config_schema(saved=True)) for p in dirs.values()]
    for seed, (run, cfg) in zip(dirs, saved):
        if cfg.get("seed") != seed:
            raise RunError(f"{run.file(CONFIG)}: seed {cfg.get('seed')!r}, expected {seed} (the directory's)")
        differ = [k for k in rundir.config_diff(saved[0][1], cfg) if k != "seed" and k not in MUTABLE]
        if differ:
            raise RunError(f"{run.file(CONFIG)}: key {differ[0]!r} differs from {saved[0][0].file(CONFIG)} (the seeds "
                           "of one run share their config)")
    return saved, True


def run_seeds(args, d: dict, saved, several: bool) -> list[int]:
    """The seeds to run: ``--seed``, ``--seeds`` (distinct, in increasing order) or those of the run resumed."""
    ordered = None if args.seeds is None else cli.distinct_seeds(args.seeds, PROG)
    if saved is None:
        return [args.seed] if ordered is None else ordered
    if not several:
        if args.seeds is not None:
            cli.fail(PROG, f"--seeds: {str(args.resume)!r} is a run of one seed (--seed {saved[0][1]['seed']})")
        return [args.seed]
    seeds = [cfg["seed"] for _, cfg in saved]
    if ordered is not None and ordered != seeds:
        cli.fail(PROG, f"--seeds {' '.join(map(str, args.seeds))}: the run in {str(args.resume)!r} has seeds {seeds}")
    if args.seed != d["seed"]:
        cli.fail(PROG, f"--seed {args.seed}: {str(args.resume)!r} is a run of the seeds {seeds}")
    return seeds


def new_run_dirs(args, seeds: list[int]) -> tuple[Path, list[Path]]:
    """``--out`` (created) and where each seed's new run goes: ``--out`` itself for ``--seed``,
    ``--out/seed-<k>`` for ``--seeds``."""
    if args.seeds is None:
        out = cli.writable_dir(args.out or f"runs/neat-{args.filter}-s{args.seed}", PROG)
        return out, [out]
    out = cli.writable_dir(args.out or f"runs/neat-{args.filter}-seeds", PROG)
    if (out / CONFIG).exists():
        raise RunError(f"{out}: holds a run of one seed; a run of several seeds needs another --out")
    dirs = [out / f"seed-{k}" for k in seeds]
    for p in dirs:  # all refused before any is written
        if p.exists() and (not p.is_dir() or rundir.holds_files(p)) and not args.overwrite:
            raise RunError(f"{p}: already holds a run; pass --resume {out} to continue it or --overwrite to replace it")
    return out, dirs


CAR_BYTES = 512  # a floor per car of the batched env (its pose, readings, progress, flags)
PARTICLE_BYTES = 16  # a floor per particle of a filter's state and weight


def memory_needed(args, seeds: int, pop_size: int) -> dict[str, float]:
    """A floor of the memory the runs hold, by what it comes from, each named by its counts (see
    :func:`trainers.cli.check_memory`): the batched env of every genome's episodes and the re-test env (each car
    with its filter's particles), and the genomes."""
    filters = configs.load("car")["filter"]
    particles = {"pf": 5 * filters["radar"]["num_particles"], "learned": 5 * filters["radar"]["num_particles"],
                 "pose": filters["pose"]["num_particles"]}.get(arm(args), 0)
    per_car = CAR_BYTES + particles * PARTICLE_BYTES
    car = f"({CAR_BYTES} bytes" + (f" + {particles} particles x {PARTICLE_BYTES} bytes)" if particles else ")")
    cars = seeds * pop_size * args.episodes_per_genome
    return {f"the env: {seeds} seed(s) x pop_size {pop_size} x episodes_per_genome {args.episodes_per_genome} cars "
            f"x {car}": cars * per_car,
            f"the re-test env: {seeds} seed(s) x retest_episodes {args.retest_episodes} cars x {car}":
                seeds * args.retest_episodes * per_car,
            f"the genomes: {seeds} seed(s) x pop_size {pop_size} x 4 kB": seeds * pop_size * 4000}


def arm(args) -> str:
    """The arm of ``envs.car_arms`` the flags name: ``--filter``; ``pf`` with ``--pf-model pose`` (``learned``) is
    ``pose`` (``learned``)."""
    return args.pf_model if args.filter == "pf" and args.pf_model in ("pose", "learned") else args.filter


def main(argv: list[str] | None = None, make_env=None) -> dict:
    """One run (``--seed``): its metrics. Several (``--seeds``): ``{seed: metrics}``.

    ``make_env(arm, batch_size, **car_kwargs)``: the env the genomes drive in (default
    ``envs.car_arms.car_env``); a study passes its own to evaluate another input.
    """
    # 1. Arguments: defaults from configs/ (or the run being resumed); every check before anything is written.
    argv = sys.argv[1:] if argv is None else list(argv)
    pre = cli.OneLineParser(prog=PROG, add_help=False)
    pre.add_argument("--config", type=cli.yaml_file)
    pre.add_argument("--resume", type=Path)
    known, _ = pre.parse_known_args(argv)
    d, saved, several = defaults(), None, False
    try:
        if known.resume is not None:
            saved, several = open_saved(known.resume)
            d |= {k: saved[0][1][k] for k in EXPERIMENT}
        if known.config is not None:  # its values, checked, are the flags' defaults (as values, never as words)
            d |= {k: v for k, v in validate(known.config, config_schema(saved=False), "--config", partial=True).items()
                  if v is not None}
        args = build_parser(d).parse_args(argv)
        seeds = run_seeds(args, d, saved, several)
        cfg = {k: getattr(args, k) for k in EXPERIMENT} | {"input_scale": configs.load("car")["radar"]["input_scale"]}
        if saved is None:
            cfg["neat"] = read_ini(neat_path(args.neat_config))
            load_config(neat_path(args.neat_config))  # a broken file fails here
        else:
            for run, old in saved:
                new = cfg | {"seed": old["seed"]} if several else cfg
                for key in [k for k in EXPERIMENT if new[k] != old.get(k) and k not in MUTABLE]:
                    cli.fail(PROG, f"--{key.replace('_', '-')} {new[key]!r} differs from {old.get(key)!r} in "
                                   f"{run.file(CONFIG)}; a resumed run keeps its config (start a new run instead)")
            if args.out is not None and args.out.resolve() != args.resume.resolve():
                cli.fail(PROG, f"--out {str(args.out)!r} and --resume {str(args.resume)!r} differ")
            cfg["neat"], cfg["input_scale"] = saved[0][1]["neat"], saved[0][1]["input_scale"]
        if args.generations > MAX_GENERATIONS:
            cli.fail(PROG, f"--generations {args.generations}: expected at most {MAX_GENERATIONS} (the paper's bound)")
        if args.pop_size is not None and args.pop_size < 2:
            cli.fail(PROG, f"--pop-size {args.pop_size}: expected at least 2")
        pop_size = args.pop_size or int(cfg["neat"].get("NEAT", {}).get("pop_size", "1"))
        try:
            cli.check_memory(memory_needed(args, len(seeds), pop_size))
        except ValueError as e:  # the counts of a resumed run come from its config.json
            raise ValueError(f"{saved[0][0].file(CONFIG)}: {e}" if saved is not None else str(e)) from None

        def evaluator_at(angle_noise, distance_noise):  # the arm's env at a noise level, for batches of cars
            car = {k: getattr(args, k) for k in CAR} | {"filter_map_shift": tuple(args.filter_map_shift)}
            if arm(args) == "learned":
                car["radar_model"] = args.radar_model
            factory = functools.partial(make_env or car_env, arm(args), track=args.track, angle_noise=angle_noise,
                                        distance_noise=distance_noise, max_steps=args.max_steps, device=args.device,
                                        **car)
            return neat_batch.Evaluator(factory, args.episodes_per_genome, args.max_steps, cfg["input_scale"],
                                        args.device, DTYPES[args.dtype])

        evaluator = evaluator_at(args.angle_noise, args.distance_noise)
        evaluator.env(1)  # a bad --track fails here, before the run directory is touched
        out, dirs = new_run_dirs(args, seeds) if saved is None else (Path(args.resume), [r.path for r, _ in saved])
    except ValueError as e:  # RunError, a bad config or track, a run too big for the memory: one line
        cli.fail(PROG, e)

    # 2. The run directories, each written by this process alone until its metrics.json is (the directory of
    #    several seeds' runs too): new ones (refusing another run's unless --overwrite), or the saved state.
    with cli.hold(PROG, *([out] if args.seeds is not None or several else []), *dirs):
        labels = [f"seed {k:>{len(str(max(seeds)))}}  " if args.seeds is not None or several else "" for k in seeds]
        try:
            if saved is None:
                runs = [SeedRun.start(path, cfg | {"seed": k}, neat_path(args.neat_config), args.overwrite,
                                      args.quiet, label) for path, k, label in zip(dirs, seeds, labels)]
            else:
                runs = [SeedRun.resume(run, cfg | {"seed": old["seed"]}, args.quiet, label)
                        for (run, old), label in zip(saved, labels)]
                for r in runs:
                    if args.generations < r.population.generation:
                        cli.fail(PROG, f"--generations {args.generations}: the checkpoint in {r.run.path} holds "
                                       f"{r.population.generation}")
                for r in runs:
                    r.run.write_json(CONFIG, cfg | {"seed": r.seed})  # a longer --generations is kept
                    r.run.file(METRICS).unlink(missing_ok=True)
        except ValueError as e:  # RunError, a checkpoint of no use and none to fall back to: one line
            cli.fail(PROG, e)
        share = rundir.CoreShare(args.threads)
        try:
            metrics = evolve_and_finish(runs, args, evaluator, evaluator_at(args.retest_angle_noise,
                                                                            args.retest_distance_noise))
        except KeyboardInterrupt:
            raise cli.interrupted(PROG, out, runs=dirs) from None
        finally:
            share.close()
    return metrics if args.seeds is not None or several else metrics[runs[0].seed]


def evolve_and_finish(runs: list[SeedRun], args, evaluator, higher_noise) -> dict[int, dict]:
    """Evolve every seed's population, re-test the winners and write each seed's files; ``{seed: metrics}``."""
    # 3. Evolution: each seed's neat-python loop; all seeds' genomes evaluated in one batched rollout per generation.
    start = time.perf_counter()
    neat_batch.evolve(runs, evaluator, args.generations)
    wall = time.perf_counter() - start

    # 4. The winners, side by side: re-tested at the training and the higher noise; their trajectories; the files.
    winners = [[r.population.best_genome] for r in runs]
    draws = [[r.draw_seed() for _ in range(3)] for r in runs]  # in the order a run of one seed draws them
    config = runs[0].population.config
    trained = evaluator.returns(winners, config, [s[0] for s in draws], episodes=args.retest_episodes)
    higher = higher_noise.returns(winners, config, [s[1] for s in draws], episodes=args.retest_episodes)
    drives = evaluator.returns(winners, config, [s[2] for s in draws], episodes=1, record_pose=True)
    return {r.seed: finish(r, args, wall, (trained[i][0], (args.angle_noise, args.distance_noise)),
                           (higher[i][0], (args.retest_angle_noise, args.retest_distance_noise)), drives[i])
            for i, r in enumerate(runs)}


def finish(r: SeedRun, args, wall: float, trained, higher, drive) -> dict:
    """Write one seed's files (``metrics.json`` last) and return its metrics."""
    run, history, winner, config = r.run, r.history, r.population.best_genome, r.population.config
    run.write_json("history.json", history)
    run.write_json("winner.json", {"genome": neat_state.genome_to_data(winner),
                                   "network": network_to_dict(winner, config)})
    returns, poses = drive
    trajectory = poses[:, 0, :2].cpu().numpy().astype(np.float64)

    def save_trajectory(tmp):
        with open(tmp, "wb") as f:
            np.save(f, trajectory)

    rundir.replace_from_temp(run.file("winner_trajectory.npy"), save_trajectory)
    if not args.no_plots:
        noise = f"noise {args.angle_noise:g} deg / {args.distance_noise:g} px"
        plots.neat_fitness({args.filter: [run.path]}, run.file("fitness.png"), title=f"NEAT, {args.filter}, {noise}")
        plots.neat_trajectory(run.path, run.file("trajectory.png"))

    def summary(returns, noise):
        r, (angle, distance) = returns.reshape(-1), noise
        return {"angle_noise": angle, "distance_noise": distance, "episodes": r.numel(), "mean": float(r.mean()),
                "std": float(r.std(unbiased=False)), "returns": r.tolist()}

    last = history[-1]
    metrics = {"generations": len(history), "best": last["best"], "mean": last["mean"],
               "winner": {"key": winner.key, "fitness": winner.fitness, "nodes": len(winner.nodes),
                          "connections": sum(c.enabled for c in winner.connections.values())},
               "retest": {"trained": summary(*trained), "higher": summary(*higher)},
               "trajectory_return": float(returns[0, 0]), "trajectory_steps": poses.shape[0] - 1,
               "first_generation": r.first_generation, "generations_run": r.generations_run,
               "seconds_per_generation": sum(row["seconds"] for row in history) / len(history), "wall_s": wall,
               "best_per_generation": [row["best"] for row in history],
               "mean_per_generation": [row["mean"] for row in history]}
    run.write_json(METRICS, metrics)
    if not args.quiet:
        print(f"{r.label}done: {len(history)} generations, best {last['best']:.1f}, mean {last['mean']:.1f}; "
              f"winner re-test {metrics['retest']['trained']['mean']:.1f} (trained noise), "
              f"{metrics['retest']['higher']['mean']:.1f} (higher); files in {run.path}")
    return metrics


if __name__ == "__main__":
    cli.entry(main, PROG)
