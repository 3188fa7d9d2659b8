# The NEAT trainer's own settings (paper Sec. "Car Navigation (NEAT)"); neat-python's settings are in
# the neat-python config file named here, and the task's numbers (track, radars, noise, steps, the
# filters' particle counts) in the task config. Every key but max_generations and sweep is a flag of
# `python -m trainers.neat` (underscores as dashes) and can be set with --config FILE.
task: car                    # the task config (configs/car.yaml) this trainer runs on
neat_config: neat.ini        # neat-python's config file: a name in configs/ or a path
filter: none                 # none | pf
pf_model: radar              # the filter's model: radar (one PF per radar, the paper's) | pose (localisation)
                             # | learned (one PF per radar with the prediction of radar_model)
radar_model: null            # pf_model learned: the model.pt of python -m trainers.radar_model
track: default               # a built-in track name or a PNG map
generations: 20
max_generations: 40          # the paper's upper bound on --generations
episodes_per_genome: 3       # a genome's fitness is its mean return over this many episodes (own noise draws)
dtype: float64               # of the batched networks
device: cpu
threads: 1                   # torch CPU threads (0: an even share of torch's default among the runs on the machine); the per-step tensors are small
seed: 0
# the winner re-tested after training, at the training noise and at this higher noise
retest_angle_noise: 30.0     # deg
retest_distance_noise: 75.0  # px
retest_episodes: 20
# the sweep (trainers.experiments.neat_sweep, and the reproduction's neat stage): every arm at every
# (angle deg, distance px) noise level over the paper's range (angle 0-20 deg, distance 0-50 px), on every
# car setting and track, each arm's seeds side by side
sweep:
  noise_levels: [[0, 0], [10, 25], [20, 50]]
  # none: raw readings; oracle: the true ones (the upper bound); dead-reckoning: the pose filter without its
  # measurement update (the trivial estimator with its knowledge); pf: one particle filter per radar (the
  # paper's); pose: Monte Carlo localisation on the map
  filters: [none, oracle, dead-reckoning, pf, pose]
  # deterministic: the paper's car, which follows the filters' model exactly (dead reckoning is exact on it);
  # actuation: a car that differs from it (flags of the trainer): per-step heading and speed noise and a
  # random start, none of which any filter sees
  cars:
    deterministic: {}
    actuation: {--heading-noise: 1.0, --speed-noise: 1.0, --start-spread: 10.0, --start-heading-spread: 3.0}
  tracks: [default, tutorial]   # the procedural track, and envs/maps/tutorial.png (a map drawn as users draw them)
  seeds: [0, 1, 2]
