# The 5-tendon robot of the paper's plane (figure-eight) and double-sphere tasks.
# Huang et al. 2021 (arXiv 2110.07789), Sec. V; same mechanics as ../shared/robots/lab_plane_robot.toml.
# Routing: tendon at D(s) [sin θ(s), cos θ(s), 0] in the body frame; polynomials lowest order first.
name: paper_plane
backbone:
  length: 0.2            # m
  outer_radius: 0.01     # m
  inner_radius: 0.0      # m
  youngs_modulus: 2.1e6  # Pa
  poisson_ratio: 0.3
  n_nodes: 41            # 5 mm segments
  n_colloc: 32           # strains solved at 32 Chebyshev points instead of 81 grid points:
                         # within 1e-12 m (positions) / 1e-7 1/m (u) of the grid solve, 2.5x faster
tendons:
  - {theta: [0.0],                 distance: [0.01], max_tension: 20.0}   # straight
  - {theta: [2.0943951023931953],  distance: [0.01], max_tension: 20.0}   # straight, +120 deg
  - {theta: [-2.0943951023931953], distance: [0.01], max_tension: 20.0}   # straight, -120 deg
  - {theta: [1.5707963267948966, 20.0],   distance: [0.01], max_tension: 20.0}  # helix, 0.64 rev
  - {theta: [-1.5707963267948966, -20.0], distance: [0.01], max_tension: 20.0}  # helix, opposite
insertion: {enabled: false}
rotation: {enabled: false}
