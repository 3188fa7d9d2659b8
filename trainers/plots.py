"""Figures, each drawn from a run's saved files (so any figure can be redrawn without rerunning).

The core here is shared by every trainer; each trainer's own figures follow in a section of their own.
Every figure is a PNG written atomically (a temporary file, then ``os.replace``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

LABELS = {"none": "no filter", "pf": "particle filter", "kf": "Kalman filter", "pose": "pose filter (MCL)",
          "dead-reckoning": "dead reckoning", "oracle": "oracle (true readings)", "learned": "learned filter"}


def pyplot():
    """``matplotlib.pyplot`` on the headless Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path | str, dpi: int = 110) -> None:
    """Save ``fig`` as a PNG at ``path`` atomically and close it."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.png")
    try:
        fig.tight_layout()
        fig.savefig(tmp, dpi=dpi)
        os.replace(tmp, path)
    finally:
        pyplot().close(fig)
        if tmp.exists():
            tmp.unlink()


def mean_band(ax, x, curves, label: str, alpha: float = 0.2):
    """The mean over runs of ``curves [R, T]`` as a line, with the min..max band over runs when R > 1."""
    curves = np.atleast_2d(np.asarray(curves, dtype=np.float64))
    (line,) = ax.plot(x, curves.mean(0), lw=1.2, label=label)
    if curves.shape[0] > 1:
        ax.fill_between(x, curves.min(0), curves.max(0), color=line.get_color(), alpha=alpha)
    return line


# ---- qtable figures
def _qtable_run(run: Path) -> dict:
    """What the Q-learning figures read from a run directory: its config, episode logs and evaluations."""
    from trainers.rundir import load_tensors, read_json

    run = Path(run)
    return {"config": read_json(run / "config.json"), "episodes": load_tensors(run / "episodes.pt"),
            "eval": read_json(run / "eval.json")}


def _qtable_plot_settings() -> dict:
    import configs

    return configs.load("qtable")["plots"]


def qtable_learning_curves(arms: dict[str, list[Path]], path: Path | str) -> None:
    """Average reward (sliding mean) over training per arm: the mean over its runs with their min..max band."""
    from trainers.stats import sliding_mean

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    window = 1
    for arm, runs in arms.items():
        data = [_qtable_run(r) for r in runs]
        window = data[0]["config"]["window"]
        curves = [sliding_mean(d["episodes"]["returns"].numpy(), window) for d in data]
        length = min(len(c) for c in curves)
        if length:
            mean_band(ax, np.arange(length) + window, [c[:length] for c in curves],
                      f"{LABELS.get(arm, arm)} ({len(runs)} run(s))")
    ax.set_xlabel("episode")
    ax.set_ylabel(f"average reward ({window}-episode sliding mean)")
    ax.set_title("Q-learning: average reward with and without filtering")
    ax.legend()
    save_figure(fig, path)


def qtable_late_phase(arms: dict[str, list[Path]], path: Path | str) -> None:
    """The last third of training, first run of each arm: per block of episodes the band between the lowest and
    highest sliding mean with the block mean (left), and the sliding mean smoothed further (right)."""
    from trainers.stats import sliding_mean

    settings = _qtable_plot_settings()
    plt = pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.5))
    for arm, runs in arms.items():
        d = _qtable_run(runs[0])
        returns, w = d["episodes"]["returns"].numpy(), d["config"]["window"]
        n = len(returns)
        smooth = sliding_mean(returns, w)
        x0 = n - n // 3
        late = smooth[np.arange(len(smooth)) + w - 1 >= x0]
        if late.size == 0:
            continue
        block = max(1, min(settings["late_block"], late.size))
        nb = late.size // block
        blocks = late[: nb * block].reshape(nb, block)
        xb = x0 + (np.arange(nb) + 0.5) * block
        (line,) = left.plot(xb, blocks.mean(1), lw=1.2, label=LABELS.get(arm, arm))
        left.fill_between(xb, blocks.min(1), blocks.max(1), color=line.get_color(), alpha=0.25)
        k = max(1, min(settings["late_smooth"], late.size))
        smoothed = sliding_mean(late, k)
        right.plot(x0 + np.arange(smoothed.size) + k - 1, smoothed, lw=1.2, label=LABELS.get(arm, arm))
    left.set_title(f"late phase: block mean with lower/upper bounds ({settings['late_block']}-episode blocks)")
    right.set_title(f"late phase: smoothed average reward ({settings['late_smooth']}-episode window)")
    for ax in (left, right):
        ax.set_xlabel("episode")
        ax.set_ylabel("average reward")
        ax.legend()
    save_figure(fig, path)


def qtable_paths(runs: dict[str, Path], path: Path | str) -> None:
    """Each arm's trained greedy policy on its first evaluation episode (true path, and what the agent saw),
    over the wave path's nodes and target squares."""
    from matplotlib.patches import Rectangle

    from envs.grid import GridNavEnv

    plt = pyplot()
    fig, axes = plt.subplots(1, len(runs), figsize=(5 * len(runs), 5), squeeze=False)
    for ax, (arm, run) in zip(axes[0], runs.items()):
        d = _qtable_run(run)
        env = GridNavEnv(batch_size=[1], **d["config"]["env"])
        nodes, half = env.nodes.cpu().numpy(), env.target_size / 2
        for k, (x, y) in enumerate(nodes):
            last = k == len(nodes) - 1
            ax.add_patch(Rectangle((x - half, y - half), 2 * half, 2 * half, fill=False,
                                   ec="tab:red" if last else "tab:green", lw=1.5 if last else 1))
        ax.plot(nodes[:, 0], nodes[:, 1], ":", color="tab:green", lw=0.8)
        p = d["eval"]["greedy"]["path"]
        true, seen = np.array(p["true"]), np.array(p["observation"])
        ax.plot(true[:, 0], true[:, 1], "-o", ms=3, color="tab:blue", label="true path")
        ax.plot(seen[:, 0], seen[:, 1], ":x", ms=3, color="tab:orange", label="what the agent sees")
        ax.set_xlim(env.lo, env.hi)
        ax.set_ylim(env.lo, env.hi)
        ax.set_aspect("equal")
        ax.set_title(f"{LABELS.get(arm, arm)}: {'reached the target' if p['success'] else 'failed'}")
        ax.legend(loc="upper left", fontsize=8)
    save_figure(fig, path)


def qtable_sweep(levels: dict[str, dict[str, list[Path]]], path: Path | str) -> None:
    """Greedy success rate against the noise level, per arm (``{level label: {arm: [run dirs]}}``): the mean
    over runs with the runs' min..max as error bars."""
    from trainers.rundir import read_json

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    names = list(levels)
    arms = [a for a in ("none", "kf", "pf") if any(a in by_arm for by_arm in levels.values())]
    for j, arm in enumerate(arms):
        xs, means, err = [], [], [[], []]
        for i, name in enumerate(names):
            if arm not in levels[name]:
                continue
            rates = [100 * read_json(Path(r) / "metrics.json")["eval"]["success_rate"] for r in levels[name][arm]]
            xs.append(i + (j - (len(arms) - 1) / 2) * 0.06)
            means.append(float(np.mean(rates)))
            err[0].append(means[-1] - min(rates))
            err[1].append(max(rates) - means[-1])
        ax.errorbar(xs, means, yerr=err, marker="o", capsize=3, label=LABELS[arm])
    ax.set_xticks(range(len(names)), names, rotation=15)
    ax.set_ylabel("greedy success rate (%)")
    ax.set_ylim(0, 102)
    ax.set_title("Q-learning: greedy success against observation noise")
    ax.legend()
    save_figure(fig, path)


def qtable_run_figures(run: Path | str) -> None:
    """One run's learning curve, late phase and path, written into the run directory."""
    run = Path(run)
    arm = _qtable_run(run)["config"]["filter"]
    qtable_learning_curves({arm: [run]}, run / "learning_curve.png")
    qtable_late_phase({arm: [run]}, run / "late_phase.png")
    qtable_paths({arm: run}, run / "path.png")


# ---- dqn figures
def _dqn_series(rows: list[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(frames, values)`` of the history rows holding ``key``."""
    pts = [(r["frames"], r[key]) for r in rows if r.get(key) is not None]
    return np.array([p[0] for p in pts]), np.array([p[1] for p in pts], dtype=np.float64)


def dqn_run_figures(run: Path | str, window: int = 20) -> None:
    """``returns.png`` and ``success.png`` of a DQN run, from its ``history.json``: training episodes per
    iteration with their ``window``-iteration sliding mean, and the greedy evaluations."""
    from trainers.rundir import read_json
    from trainers.stats import sliding_mean

    run = Path(run)
    rows = read_json(run / "history.json")
    title = f"DQN, {LABELS.get(read_json(run / 'config.json')['env']['filter'], '')}"
    plt = pyplot()
    for key, ylabel, name in (("return", "episode return", "returns.png"), ("success", "success rate", "success.png")):
        fig, ax = plt.subplots(figsize=(7, 4))
        x, y = _dqn_series(rows, f"train_{key}")
        ax.plot(x, y, color="tab:blue", alpha=0.25, lw=0.8, label="training episodes (exploring)")
        if len(y) >= window:
            ax.plot(x[window - 1:], sliding_mean(y, window), color="tab:blue", label=f"{window}-iteration mean")
        x, y = _dqn_series(rows, f"eval_{key}")
        ax.plot(x, y, "o-", color="tab:red", label="greedy evaluation")
        ax.set(xlabel="frames", ylabel=ylabel, title=title)
        ax.legend(loc="best", fontsize=8)
        save_figure(fig, run / name)


def dqn_compare_figure(arms: dict[str, list[Path]], path: Path | str) -> None:
    """Greedy success during training (mean and min..max over runs) and the final greedy success per arm."""
    from trainers.rundir import read_json

    plt = pyplot()
    fig, (ax_curve, ax_bar) = plt.subplots(1, 2, figsize=(11, 4))
    for i, (arm, runs) in enumerate(arms.items()):
        curves = [_dqn_series(read_json(Path(r) / "history.json"), "eval_success") for r in runs]
        n = min(len(x) for x, _ in curves)
        if n:
            mean_band(ax_curve, curves[0][0][:n], [y[:n] for _, y in curves], LABELS.get(arm, arm))
        final = [read_json(Path(r) / "metrics.json")["success_rate"] for r in runs]
        ax_bar.bar(i, np.mean(final), color=f"C{i}")
        ax_bar.scatter(np.full(len(final), i), final, color="k", s=12, zorder=3)
    ax_curve.set(xlabel="frames", ylabel="greedy success during training", ylim=(-0.02, 1.02))
    if ax_curve.lines:
        ax_curve.legend()
    ax_bar.set_xticks(range(len(arms)), [LABELS.get(a, a) for a in arms])
    ax_bar.set(ylabel="final greedy success", ylim=(0, 1.02))
    save_figure(fig, path)


# ---- neat figures
def neat_fitness(curves: dict[str, list[Path]], path: Path | str, title: str = "") -> None:
    """Mean and best fitness per generation (the paper's NEAT figures) from each run's ``history.json``:
    ``{label: [run dirs]}``, per label the mean over its runs with their min..max band."""
    from trainers.rundir import read_json

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharex=True)
    for label, runs in curves.items():
        histories = [read_json(Path(r) / "history.json") for r in runs]
        n = min(len(h) for h in histories)
        x, name = [row["generation"] for row in histories[0][:n]], f"{LABELS.get(label, label)} ({len(runs)} run(s))"
        for ax, key in zip(axes, ("mean", "best")):
            mean_band(ax, x, [[row[key] for row in h[:n]] for h in histories], name)
    for ax, name in zip(axes, ("mean fitness of the population", "best fitness")):
        ax.set_xlabel("generation")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
        ax.legend()
    if title:
        fig.suptitle(title)
    save_figure(fig, path)


def neat_trajectory(run: Path | str, path: Path | str) -> None:
    """The winner's drive (``winner_trajectory.npy``, ``[T, 2]`` px) on the run's track."""
    from envs.car import plot_track, resolve_track
    from trainers.rundir import read_json

    run, path = Path(run), Path(path)
    track = resolve_track(read_json(run / "config.json")["track"])
    trajectory = np.load(run / "winner_trajectory.npy", allow_pickle=False)
    winner = read_json(run / "winner.json")["genome"]
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.png")
    try:
        title = f"winner (genome {winner['key']}, fitness {winner['fitness']:.0f}): {len(trajectory) - 1} steps"
        plot_track(track, trajectories=[trajectory], path=tmp, title=title)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def neat_retest(levels: dict[str, dict[str, list[Path]]], path: Path | str) -> None:
    """The winners re-tested (``metrics.json`` ``retest``), ``{level label: {filter: [run dirs]}}``: their mean
    return at the training noise (left) and at the higher re-test noise (right) against the training noise
    level, per filter: the mean over runs with the runs' min..max as error bars."""
    from trainers.rundir import read_json

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharey=True)
    names = list(levels)
    filters = list(dict.fromkeys(f for by_filter in levels.values() for f in by_filter))
    higher = ""
    for ax, which in zip(axes, ("trained", "higher")):
        for j, f in enumerate(filters):
            xs, means, err = [], [], [[], []]
            for i, name in enumerate(names):
                if f not in levels[name]:
                    continue
                tests = [read_json(Path(r) / "metrics.json")["retest"][which] for r in levels[name][f]]
                values = [t["mean"] for t in tests]
                higher = f"{tests[0]['angle_noise']:g} deg / {tests[0]['distance_noise']:g} px"
                xs.append(i + (j - (len(filters) - 1) / 2) * 0.06)
                means.append(float(np.mean(values)))
                err[0].append(means[-1] - min(values))
                err[1].append(max(values) - means[-1])
            ax.errorbar(xs, means, yerr=err, marker="o", capsize=3, label=LABELS.get(f, f))
        ax.set_xticks(range(len(names)), names)
        ax.set_xlabel("training noise (deg / px)")
        ax.set_title("at the training noise" if which == "trained" else f"at the higher noise, {higher}")
        ax.grid(alpha=0.3)
        ax.legend()
    axes[0].set_ylabel("winner's mean return")
    fig.suptitle("NEAT winners re-tested")
    save_figure(fig, path)
