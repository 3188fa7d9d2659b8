# Car navigation task (paper Sec. "Car Navigation (NEAT)", Appendix B).
# Coordinates are image pixels: x = column (right), y = row (down); a heading of 0 deg points to +x
# and positive headings turn counter-clockwise on screen (left), as in the pygame tutorial.
map:
  width: 2000                  # px (paper: 2000 x 2080)
  height: 2080
  border_color: [255, 255, 255]   # PNG maps: this colour marks off-track (tutorial: white); any other is road
  border_tolerance: 64         # a pixel is off-track when each channel is within this of border_color
                               # (anti-aliased edges, JPEG noise); transparent pixels count as border_color
  start: [860, 950]            # PNG maps' default car centre: the tutorial's start (830, 920) is its 60 px
  start_heading: 0.0           #   sprite's top-left corner, so its centre is that plus 30 px; deg
  cache_dir: ~/.cache/torchpf/tracks   # PNG maps' built tracks (.npz), keyed by the file's bytes and these
                               # settings, so a run or a sweep builds a map once; null: no disk cache
  cache_max_bytes: 1000000000  # cap on cache_dir's entries; each save deletes the least recently used over it.
                               # An entry is ~5.1 bytes per map pixel (measured: 21 MB for the 2000 x 2080 map,
                               # 82 MB at max_pixels), so 1 GB holds ~45 paper-sized maps or 12 of the largest;
                               # null: no cap
  max_pixels: 16000000         # largest PNG map (width x height px) that is built: a larger one is refused from
                               # the file's header before decoding (a tiny file can hold a huge image). This
                               # bounds the build's memory: the peak is ~95 B/px for a map 35 % road (the 2000 x
                               # 2080 = 4.2 M px paper-sized map: +0.4 GB, 2.4 s) up to ~200 B/px for one nearly
                               # all road, so at 16 M px +1.5 to +3.1 GB and 10-16 s (measured, one thread)
  road_color: [64, 64, 64]        # colour to_png() paints the road
  distance_cap: 80             # px; the distance field (sphere tracing) saturates here
track:
  default: paper               # built-in track used by CarEnv(track="default")
  sample_spacing: 2.0          # px between centre-line samples
  arc_cell: 4                  # px; progress along a centre line is looked up on cells this size
  progress_cell: 2             # px; without a centre line (PNG maps) progress is the geodesic distance
                               # along the road from the start line, computed and looked up on cells this size
  progress_cut: 4              # px behind the start where the road is cut: a lap's progress wraps there
  margin: 24                   # px kept free between the road and the map edge
  checkpoint_spacing: 250      # px of progress between checkpoints (rounded to divide the lap evenly)
  # Procedural closed tracks: a polar curve r(phi) = radius * (1 + sum a_k cos(k phi + p_k)),
  # placed so the car's start lies on its centre line, heading along it, then scaled about the start
  # to fit the map. harmonics: [k, a_k, p_k (rad)]; a seed jitters every phase by N(0, phase_jitter).
  phase_jitter: 0.3
  shapes:
    paper: {width: 130, radius: 800, harmonics: [[3, 0.34, 0.0], [5, 0.07, 0.6]]}   # default: tight turns
    oval: {width: 170, radius: 800, harmonics: [[2, 0.25, 0.0]]}
    clover: {width: 120, radius: 800, harmonics: [[4, 0.30, 0.0], [8, 0.03, 0.0]]}
    wavy: {width: 110, radius: 800, harmonics: [[6, 0.12, 0.0], [2, 0.15, 1.0]]}
    circle: {width: 150, radius: 700, harmonics: []}
car:
  size: 40                     # px, square sprite; a corner on border = crash
  start: [830, 920]            # centre, px (paper)
  start_heading: 0.0           # deg
  start_speed: 20              # px per step (paper: ~20)
  min_speed: 12
  max_speed: 40                # the tutorial has no cap; ours is a config value
  speed_step: 2
  turn_deg: 10
  max_steps: 500
actions: [left, right, slower, faster]   # index order of the 4 discrete actions
radar:
  angles_deg: [-90, -45, 0, 45, 90]      # relative to the heading (negative: right)
  max_length: 300              # px
  input_scale: 30              # the tutorial feeds the net distance / 30
noise:
  angle_noise: 0.0             # deg, sigma_theta on each ray's direction (paper sweeps 0-20)
  distance_noise: 0.0          # px, sigma_d on each reading (paper sweeps 0-50)
# The car differs from any filter's model (all 0 by default: the paper's exact, deterministic car; with every
# knob at 0 nothing new is drawn and every trajectory is bit for bit the paper setting's).
actuation:
  heading_noise: 0.0           # deg, sigma: after the commanded turn the heading gets N(0, sigma^2) per car per step
  speed_noise: 0.0             # px, sigma: the car moves max(0, speed + N(0, sigma^2)) px this step (a slip); the
                               #   speed state (pose, speed keys) stays the commanded one
random_start:
  start_spread: 0.0            # px, sigma of the start's x and of its y about the nominal start, drawn at every reset
  start_heading_spread: 0.0    # deg, sigma of the start heading about the nominal start heading
  candidates: 16               # draws per car and reset: the first whose footprint is clear of the border is
                               #   used, the nominal start when none is
filter_map:                    # the map a map-based filter is given (env.filter_track), which may differ from the env's
  shift: [0, 0]                # (dx, dy) whole px: the filter's border raster is the env's moved by this
  blur: 0.0                    # px, sigma of a Gaussian blur of the border occupancy, re-thresholded at 0.5
reward:
  checkpoint_bonus: 100.0      # per checkpoint passed (on top of the px of progress along the centre line)
filter:
  radar:                       # the paper's filter: one PF per radar, state = the reading (px)
    num_particles: 30
    # px, per radar (-90, -45, 0, 45, 90), added to the turn-aware local-wall prediction. The prediction's
    # own one-step RMSE from true readings (the centering driver on the default track, 32 cars x 300 steps)
    # is [1.9, 40, 3.1, 26, 1.8] px on straight steps and [1.9, 64, 64, 32, 1.5] on turning ones; in the
    # loop the local walls come from noisy estimates, and these larger side and front values measured
    # lower errors at 10 deg / 25 px and 20 deg / 50 px than the one-step figures (side rays 12.6 against
    # 14.8 px and 25.6 against 31 px)
    process_sigma: [4.0, 40.0, 10.0, 25.0, 4.0]
    turn_sigma: [4.0, 40.0, 60.0, 25.0, 4.0]     # px, extra (in quadrature) on a turning step
    sigma_floor: 2.0           # px, observation sigma = sqrt(floor^2 + sigma_d^2 + (px_per_deg sigma_theta)^2)
    px_per_deg: 3.0
  pose:                        # Monte Carlo localisation on the known map, state = (x, y, heading)
    num_particles: 100
    prior_sigma_xy: 4.0        # px around the known start
    prior_sigma_heading: 2.0   # deg
    process_sigma_xy: 2.0      # px per step
    process_sigma_heading: 1.0 # deg per step
    sigma_floor: 4.0           # px, as for the radar filter
    px_per_deg: 3.0
    outlier_weight: 0.1        # mixture weight of a uniform [0, max_length] outlier component
