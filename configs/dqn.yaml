# DQN from TorchRL's own parts, the filter in the transform stack (SPEC "trainers/dqn", issue 7).
# Every key is a flag of `python -m trainers.dqn` (underscores become dashes: --total-frames).
# null means "take the value from the task config" (configs/grid.yaml or configs/car.yaml) or,
# for the keys marked [task], from the `tasks:` section below for the chosen task.
task: grid                   # task config naming the env: grid (GridNavEnv) | car (CarEnv)
filter: pf                   # none | kf | pf (kf: grid only)
seed: 0
device: cpu                  # cpu | cuda | cuda:N (env, filter, networks and replay buffer all live here)
num_threads: 1               # torch CPU threads (0: torch's default); small nets on a shared 2-core box: 1
out: runs/dqn                # run directory (config, metrics, weights, checkpoint, figures)

# collection
num_envs: 32                 # parallel episodes in the one batched env
total_frames: 200000         # env steps over all envs
frames_per_batch: 256        # frames per collector iteration (a multiple of num_envs)
init_random_frames: 5000     # uniformly random actions first (the collector's own option)

# exploration: EGreedyModule, epsilon annealed linearly over eps_frames collected frames
eps_init: 1.0
eps_end: 0.05
eps_frames: 100000

# replay buffer: TensorDictReplayBuffer over LazyTensorStorage, uniform sampling
buffer_size: 100000          # frames
batch_size: 256              # frames per gradient step
updates_per_batch: 32        # gradient steps per collector iteration (1 per 8 frames)
checkpoint_replay: true      # store the replay buffer's contents in checkpoints (false: resume refills it)

# Q network: QValueActor over an MLP, DQNLoss(double_dqn=True, delay_value=True), SoftUpdate, Adam
hidden: [128, 128]           # MLP hidden widths
activation: relu             # relu | tanh | elu
lr: 0.001
gamma: 0.99
loss_function: smooth_l1     # l2 | l1 | smooth_l1
tau: 0.01                    # SoftUpdate: target <- (1 - tau) target + tau online, each gradient step
max_grad_norm: 10.0          # gradient-norm clip (0 disables)

# filters
num_particles: null          # [task] particles per filter
resampling: systematic       # systematic | stratified | multinomial | residual
ess_threshold: 0.5           # resample when ESS < ess_threshold * N

# env overrides (null: the task config's value)
obs_model: null              # grid: radar | cartesian
obs_sigma: null              # grid: cartesian observation noise
range_sigma: null            # grid: radar range noise
bearing_sigma: null          # grid: radar bearing noise (rad)
process_sigma: null          # grid: process noise
angle_noise: null            # car: radar direction noise (deg); null: tasks.car.angle_noise
distance_noise: null         # car: radar distance noise (px); null: tasks.car.distance_noise
car_filter: radar            # car: radar (one PF per radar) | pose (Monte Carlo localisation), if the env offers it

# agent input and reward scaling (TorchRL transforms: ObservationNorm, RewardScaling)
reward_scale: null           # [task] reward fed to the loss = reward * reward_scale (returns are logged unscaled)
target_input: null           # [task] grid: also feed the next node's index / number of nodes

# logging, evaluation, checkpoints
log_every: 10                # iterations between progress lines
eval_every: 25000            # frames between greedy evaluations during training (0: only at the end)
eval_episodes: 1000          # noisy episodes of the final greedy evaluation (batched: one env of this batch)
eval_episodes_during: 200    # noisy episodes of each evaluation during training
eval_seed: 1000003           # seed of the evaluation env and filter (fixed: every evaluation sees the same draws)
checkpoint_every: 50000      # frames between checkpoints (one more at the end)

tasks:                       # per-task defaults for the keys marked [task]
  grid:
    num_particles: 500       # the paper's 500
    reward_scale: 0.001      # -50 000 .. +8 000 -> -50 .. +8
    target_input: true       # the Q-table's "next-node index" option, as a scalar in [0, 1]
  car:
    num_particles: null      # null: the car config's filter.<car_filter>.num_particles
    reward_scale: 0.01       # ~20 px of progress per step -> 0.2
    target_input: false
    angle_noise: 10.0        # deg: a noisy setting (the car config's own default is noise-free)
    distance_noise: 25.0     # px
