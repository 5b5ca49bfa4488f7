# flysend scenario on a SLAM map as map_saver writes it (TurtleBot3 world: hexagonal arena, 3 x 3
# pillars; 254 free, 0 occupied, 205 unknown all around the arena and inside the pillars).
# Cells are the map file's 1-indexed (x, y), (1, 1) the lower-left pixel.
name: turtlebot3_world
map: maps/turtlebot3_world.yaml
unknown: occupied       # space the robot never saw is not space to drive through (the default)
crop_known: false       # true: plan on the arena's bounding box only (smaller b0, faster)

params:
  n_s: 3
  n_h: 7

team:
  supporter: [69, 58]
  seekers:
    - {start: [32, 58], goal: [104, 62]}
    - {start: [58, 90], goal: [80, 28]}

sim:
  budget_cells: 27
