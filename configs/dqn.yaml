# DQN from TorchRL's own parts, the filter in the env's transform stack (python -m trainers.dqn).
# Grouped as TorchRL's sota-implementations configs; every key below (but `tasks`) is one flag of the
# same name, underscores as dashes (--total-frames). The comment after a key is its --help text.
seed: 0                      # seed of torch, numpy, Python, the env and the filter
device: cpu                  # cpu | cuda | cuda:N: env, filter and networks (replay stays in CPU memory)
threads: 1                   # torch CPU threads (0: an even share of torch's default among the runs on the machine); small nets run fastest on 1

env:
  task: grid                 # grid (GridNavEnv) | car (CarEnv)
  track: default             # car: a built-in track name or the path of a PNG map
  filter: pf                 # what the agent sees: none (the raw measurement) | kf (Kalman/EKF, grid) | pf
  num_envs: 32               # parallel episodes in the one batched env
  num_particles: null        # particles per filter (null: the filter's default, 500 on the grid)
  resampling: systematic     # PF resampling: systematic | stratified | multinomial | residual
  ess_threshold: 0.5         # the PF resamples when ESS < ess_threshold x N
  car_filter: radar          # car PF: radar (one PF per radar) | pose (Monte Carlo localisation)
  obs_model: null            # grid sensor: radar | cartesian (null: configs/grid.yaml)
  obs_sigma: null            # grid Cartesian observation noise (null: configs/grid.yaml)
  range_sigma: null          # grid radar range noise (null: configs/grid.yaml)
  bearing_sigma: null        # grid radar bearing noise, rad (null: configs/grid.yaml)
  process_sigma: null        # grid process noise (null: configs/grid.yaml)
  angle_noise: 10.0          # car radar direction noise, deg
  distance_noise: 25.0       # car radar distance noise, px
  reward_scale: null         # reward fed to the loss = reward x this (null: tasks.<task>.reward_scale)
  target_input: true         # grid: add the next node's index / number of nodes to the agent input

collector:
  total_frames: 200000       # env steps over all envs, rounded up to whole batches
  frames_per_batch: 256      # frames per collector iteration (a multiple of num_envs)
  init_random_frames: 5120   # frames of uniformly random actions before the policy acts and learns
  eps_init: 1.0              # initial epsilon of EGreedyModule
  eps_end: 0.05              # final epsilon
  eps_frames: 100000         # frames over which epsilon anneals linearly

buffer:
  buffer_size: 100000        # replay capacity, frames (TensorDictReplayBuffer over LazyTensorStorage)
  batch_size: 256            # frames per gradient step, sampled uniformly
  checkpoint_replay: true    # keep the buffer's contents in checkpoints (false: a resume refills it)

network:
  hidden: [128, 128]         # MLP hidden widths of the QValueActor
  activation: relu           # relu | tanh | elu

loss:
  gamma: 0.99                # discount
  loss_function: smooth_l1   # DQNLoss(double_dqn=True, delay_value=True) loss: l2 | l1 | smooth_l1
  tau: 0.01                  # SoftUpdate per gradient step: target <- (1 - tau) target + tau online
  updates_per_batch: 32      # gradient steps per collector iteration

optim:
  lr: 0.001                  # Adam learning rate
  max_grad_norm: 10.0        # gradient-norm clip (0 disables)

logging:
  out: runs/dqn              # run directory
  log_every: 10              # iterations between progress lines
  eval_every: 25000          # frames between greedy evaluations during training (0: only at the end)
  eval_episodes: 1000        # noisy episodes of the final greedy evaluation (one batched env)
  eval_episodes_during: 200  # noisy episodes of each evaluation during training
  eval_seed: 1000003         # seed of the evaluation env and filter (every evaluation sees the same draws)
  checkpoint_every: 50000    # frames between checkpoints; each starts fresh episodes (one more at the end)
  figures: true              # draw returns.png and success.png at the end

# Not flags: per-task values of the env keys left null, and the compare grid (trainers.experiments).
tasks:
  grid:
    reward_scale: 0.001      # -50 000 .. +8 000 -> -50 .. +8
  car:
    reward_scale: 0.01       # ~20 px of progress per step -> 0.2
compare:
  filters: [none, kf, pf]
  seeds: 2                   # seeds per filter: 0, 1, ...
