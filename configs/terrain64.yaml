# flysend scenario: 64x64 terrain (the same terrain at twice the resolution)
# Every parameter of the framework lives here; defaults are the paper's parameter box
# (Section IV). lambda1, sigma and roi_weight_order are not stated by the paper: see
# docs/decisions.md. Cells are the paper's 1-indexed (x, y).
name: terrain64
map: maps/terrain64.yaml

params:
  phi_min: 0
  phi_max: 100
  phi_obs: 50
  phi_u: 50
  m: 3
  n_s: 3
  n_h: 15
  w1: 0.4
  w2: 0.6
  beta: 1.0
  alpha: 1000.0
  T: 1
  lambda1: 1.0          # not in the paper (docs/decisions.md)
  sigma: 3.0            # not in the paper (docs/decisions.md)
  roi_weight_order: increasing
  b_min_scale: 1.0      # b_min = b_min_scale * eps * B / |R|
  b0_bits: null         # null = occupancy bits + 2 x coordinate bits

# The paper's team placed at the same spots on the 64x64 map (cell c -> 2c - 1).
team:
  supporter: [15, 15]
  seekers:
    - {start: [33, 55], goal: [39, 25]}
    - {start: [17, 7], goal: [53, 61]}
    - {start: [53, 1], goal: [21, 53]}

sim:
  budget_cells: 27      # B in cells per period when the CLI gives none
  max_steps: null       # null = 4 * W * H
  trial_min_distance: null  # null = half the map side
  seed: 0               # base seed of the --trial teams
