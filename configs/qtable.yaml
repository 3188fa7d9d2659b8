# Tabular Q-learning on the grid task (paper Sec. "Q-learning" and Appendix A).
# Every training key is a flag of `python -m trainers.qtable` or settable with --config FILE.
task: grid                   # the task config (configs/grid.yaml) this trainer runs on
env:                         # overrides of the task config for this experiment (null: keep the task's value)
  obs_model: radar           # the paper reproduction: range noise 0.07, bearing noise 0.05 rad
  obs_sigma: null
  range_sigma: null
  bearing_sigma: null
  process_sigma: null
  require_all_nodes: null
filter: pf                   # none | pf | kf
episodes: 30000
num_particles: 500
num_envs: 1024               # episodes run at once (8 to 2048 gave the same success rates)
noise_guess: 1.0             # the particle filter starts from this x the true sensor sigmas
fit_noise: false             # fit the particle filter's sensor sigmas online from its own readings
fit_every: 10                # filter steps per online noise-fit step
fit_lr: 0.02                 # Adam learning rate of the online noise fit, on the log-sigmas
alpha: 0.001                 # learning rate
gamma: 0.999                 # discount
epsilon_start: 1.0           # epsilon = start * (end / start) ** (finished episodes / episodes)
epsilon_end: 1.0e-5
grid_points: 51              # the estimate is snapped to the nearest of 51 x 51 points over the domain
node_index: false            # add the next-node index to the table's state: Q [51, 51, K, A]
seed: 0
device: cpu
threads: 0                   # torch CPU threads; 0: torch's default shared evenly among the qtable runs on the machine
eval_episodes: 2000          # fresh noisy greedy episodes for the final success rate (>= 1000)
eval_seed_offset: 1000003    # evaluation seeds = training seed + this (fresh noise, never the training draws)
checkpoint_every: 5000       # episodes between checkpoints
log_every: 5000              # episodes between progress lines
window: 50                   # sliding mean of the episode reward
cv_zero_tol: 2.0             # a CV is flagged meaningless when |mean| < cv_zero_tol standard errors of the mean
confidence: 0.95             # Wilson interval of the success rates
figures: true                # draw the run's figures (learning curve, late phase, path) at the end

# Not training keys: the figures' settings, the compare and sweep grids, the paper's numbers.
plots:
  late_block: 250            # episodes per block of the late-phase band figure (min / max of the sliding mean)
  late_smooth: 1000          # window of the smoothed late-phase curve
compare:
  filters: [none, kf, pf]
  seeds: 3
sweep:
  cartesian_sigmas: [0.07, 0.25, 0.5, 1.0]
  radar: true                # also the radar model (range_sigma, bearing_sigma of the task config)
  filters: [none, kf, pf]
  seeds: 2
paper:                       # the paper's Tables 1 and 2 (Q-learning)
  filtered:
    early: {mean: 3.05e+8, variance: 4.49e+16, cv: 0.69}
    late: {mean: 6.25e+8, variance: 9.54e+13, cv: 0.016}
    success_rate: 0.6698
  unfiltered:
    early: {mean: 1.10e+8, variance: 4.33e+15, cv: 0.60}
    late: {mean: 2.44e+8, variance: 2.42e+15, cv: 0.20}
    success_rate: 0.3285
