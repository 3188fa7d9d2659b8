# The learned per-radar prediction (python -m trainers.radar_model): the per-radar particle filter of the car
# task (configs/car.yaml, filter.radar: its sensor, 30 particles and hand-written noise are the starting point)
# with a small net's correction added to the hand-written turn-aware prediction, fitted from recorded drives
# through the differentiable filter. Every key is a flag (underscores as dashes) and can be set with --config FILE.
task: car                    # the task config this trainer runs on
track: default               # a built-in track name or a PNG map
angle_noise: 10.0            # deg, sigma of the radars' ray-angle noise of the recorded drives
distance_noise: 25.0         # px, sigma of the readings' distance noise
seed: 0                      # every generator of the run is derived from it
# recorded drives: the scripted centering driver (reading the true radar, as the filter study does) and a
# weaving one (the same driver, a random turn on some steps and its own target speed) so that turns, wall
# approaches and other speeds are covered; the held-out drives come from other seeds
drives: 48                   # training drives of each driver (centering, weaving)
steps: 300                   # steps per drive at most (a car's readings count up to its crash)
heldout_drives: 32           # held-out drives of each driver
heldout_seed_offset: 1000    # the held-out drives' seeds are seed + this (+1 for the weaving driver's turns)
weave_turn_prob: 0.3         # per step, the weaving driver turns left or right at random instead
weave_min_speed: 14.0        # px per step: each weaving car holds its own target speed, uniform in this range
weave_max_speed: 34.0
# training: the filter runs over windows of the drives, many cars at once, and Adam follows the gradient of
# the objective over the window's steps (truncated: each window starts afresh around its first reading)
objective: evidence          # evidence: maximise the log marginal likelihood of the readings | error: minimise
                             #   the estimate's mean squared error against the true radar
gradient: stop_gradient      # the filter's resampling gradient: stop_gradient (unbiased evidence gradient) | soft
window: 24                   # steps per window that count in the objective
burn_in: 8                   # steps filtered before them without gradient, so the window starts from a settled cloud
batch_windows: 128           # windows per Adam step (cars x 5 radars x 30 particles at once)
epochs: 20                   # passes over the training windows (each epoch shifts the windows by a random offset)
lr: 0.005                    # Adam's learning rate
grad_clip: 10.0              # max gradient norm per step
hidden: 32                   # units in each of the net's 2 hidden tanh layers
max_correction: 30.0         # px, the bound of the net's correction (tanh x this)
# evaluation
wall_px: 150.0               # approach phase: not turning, the true front reading below this and closing
threads: 1                   # torch CPU threads
figures: true                # draw rmse_by_phase.png
