# Grid navigation task (paper Sec. Q-learning).
domain: [0.0, 12.0]          # square domain [lo, hi]^2
start: [2.8, 2.8]            # episode start; the start and the filters' prior add one process-noise draw
headings: 8                  # 0, 45, ..., 315 degrees
speeds: [0.4, 0.9, 1.4]      # 8 x 3 = 24 discrete actions
process_sigma: 0.07          # eta ~ N(0, sigma_p^2 I)
obs_model: radar             # radar (range, bearing from the site) | cartesian (z = s + eps)
obs_sigma: 0.07              # cartesian observation noise
range_sigma: 0.07            # radar range noise
bearing_sigma: 0.05          # radar bearing noise (rad)
radar_site: [0.0, 0.0]
max_steps: 100
path:
  start: [4.0, 4.0]
  end: [11.4, 11.4]
  amplitude: 2.0             # perpendicular offset amplitude * sin(2 pi * periods * t)
  periods: 2
  node_spacing: 1.1          # arc length between nodes (approximately)
  target_size: 0.8           # side of each node's target square
rewards:
  hit_numerator: 100.0       # entering the next node's square: hit_numerator / (d + hit_offset)
  hit_offset: 0.1
  out_of_domain: -50000.0    # leaving the domain, terminated
  idle_steps: 3              # steps without a hit before the idle penalty
  idle_factor: -10.0         # idle penalty: idle_factor * distance to the final target
  final: 8000.0              # entering the final square (20^3), terminated as a success
require_all_nodes: false     # success needs every node hit in order first
