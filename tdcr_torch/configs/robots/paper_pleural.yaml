# The 3-tendon robot of the paper's pleural-anatomy task, with insertion and base rotation.
# Huang et al. 2021 (arXiv 2110.07789): L = 0.20 m; helices of 1.59 revolutions (50 rad/m).
# (The lab's ../shared/robots/lab_pleural_robot.toml has the same routing with L = 0.12 m.)
name: paper_pleural
backbone:
  length: 0.2            # m
  outer_radius: 0.003    # m
  inner_radius: 0.0      # m
  youngs_modulus: 2.1e6  # Pa
  poisson_ratio: 0.3
  n_nodes: 81            # 2.5 mm segments: the 50 rad/m helices need the finer grid
  n_colloc: 48           # strains solved at 48 Chebyshev points instead of 161 grid points: within
                         # 3e-8 m (positions) / 4e-3 1/m (u) of the grid solve, 2.7x faster FK
tendons:
  - {theta: [0.0],            distance: [0.0025], max_tension: 3.5}   # straight
  - {theta: [1.571, 50.0],    distance: [0.0025], max_tension: 3.5}   # helix, 1.59 rev
  - {theta: [-1.571, -50.0],  distance: [0.0025], max_tension: 3.5}   # helix, opposite
insertion: {enabled: true, min: 0.05, max: 0.2}   # exposed length l (m)
rotation: {enabled: true}                         # base rotation beta (rad), wrapped to [-pi, pi)
