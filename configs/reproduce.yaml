# The reproduction's scales (python -m trainers.reproduce --scale NAME). Per stage: `seeds` (how many,
# from --seed; null: the trainer's own compare or sweep grid), `filters` (null: the grid's), for NEAT
# `levels` ([angle deg, distance px] pairs), `cars` (car settings: a name and its trainer flags) and
# `tracks` (null: the grid's, configs/neat.yaml's sweep), and `flags`
# passed to every unit of the stage (flag: value; a list is several words, an empty list a bare switch).
# `paper` runs every trainer at its own config's defaults, with enough seeds to decide: the grids' arms
# and levels, NEAT's three arms side by side per level.
stages: [qtable, sweep, neat, dqn]
scales:
  paper:
    description: the paper's scale, with 10 seeds per Q-learning arm, 5 per sweep point, 20 per NEAT arm, noise
      level, car setting and track, and 20 per DQN arm (enough to count runs that learned; days on 2 CPU cores)
    qtable: {seeds: 10}
    sweep: {seeds: 5}
    neat: {seeds: 20}
    dqn: {seeds: 20}
  medium:
    description: the paper's Q-learning with 3 seeds, the sweep without the particle filter (it matched the
      Kalman filter at 10x the cost), NEAT as in the paper, a short DQN
    qtable: {seeds: 3}
    sweep: {seeds: 3, filters: [none, kf]}
    neat: {seeds: 3}
    dqn:
      seeds: 2
      flags: {--total-frames: 60000, --num-particles: 100, --eps-frames: 30000, --eval-every: 20000,
              --eval-episodes: 500, --checkpoint-every: 20000}
  quick:
    description: every stage end to end in a few minutes on a laptop CPU; not the paper's numbers
    qtable:
      seeds: 2
      flags: {--episodes: 3000, --num-envs: 256, --num-particles: 100, --eval-episodes: 500, --log-every: 1000,
              --checkpoint-every: 1000}
    sweep:
      seeds: 1
      flags: {--episodes: 3000, --num-envs: 256, --num-particles: 100, --eval-episodes: 500, --log-every: 1000,
              --checkpoint-every: 1000}
    neat:
      seeds: 1
      levels: [[20, 50]]
      tracks: [default]
      flags: {--generations: 5, --pop-size: 12, --episodes-per-genome: 1, --max-steps: 300, --retest-episodes: 5}
    dqn:
      seeds: 1
      flags: {--total-frames: 20000, --num-particles: 50, --init-random-frames: 1000, --eps-frames: 10000,
              --updates-per-batch: 8, --eval-every: 0, --eval-episodes: 200, --checkpoint-every: 3000,
              --log-every: 5}
  tiny:
    description: the test suite's scale, every stage in seconds; its numbers mean nothing
    hidden: true
    qtable:
      seeds: 2
      flags: {--episodes: 150, --num-envs: 32, --num-particles: 16, --eval-episodes: 40, --log-every: 150,
              --checkpoint-every: 150}
    sweep:
      seeds: 1
      filters: [none]
      flags: {--episodes: 100, --num-envs: 32, --num-particles: 16, --eval-episodes: 30, --log-every: 100,
              --checkpoint-every: 100}
    neat:
      seeds: 1
      levels: [[20, 50]]
      filters: [none, dead-reckoning, pf, pose]
      cars: {deterministic: {}, actuation: {--heading-noise: 1.0, --start-spread: 10.0}}
      tracks: [default]
      flags: {--generations: 2, --pop-size: 6, --episodes-per-genome: 1, --max-steps: 25, --retest-episodes: 2}
    dqn:
      seeds: 1
      flags: {--total-frames: 256, --num-envs: 16, --frames-per-batch: 128, --num-particles: 16,
              --init-random-frames: 128, --eps-frames: 256, --batch-size: 32, --updates-per-batch: 1,
              --buffer-size: 1024, --eval-every: 0, --eval-episodes: 16, --eval-episodes-during: 8,
              --checkpoint-every: 256, --log-every: 1}
