# The two-segment benchmark robot of Rao, Peyron, Lilge, Burgner-Kahrs, "How to model
# tendon-driven continuum robots and benchmark modelling performance", Front. Robot. AI 7 (2021),
# with the parameters of its code (SvenLilge/tdcr-modeling, c++/main.cpp and
# matlab/Parameters/tdcr_2segments.m): two 0.2 m segments, a solid NiTi backbone of 1.4 mm
# diameter, tendons at a 10 mm pitch radius, six straight tendons, three ending at each
# segment's last disk.
#
# Routing: r = D [sin θ, cos θ, 0] in the body frame (this project's convention), so θ = 0 is the
# code's tendon at (0, r_disk) and θ = ±2π/3 are its tendons at angles −π/6 and 7π/6 from x.
# Segment 2's tendons are offset by 60° (θ = −π/3, π/3, π): every tendon has its own channel.
# (The code's main.cpp routes both segments at the same three angles.) The tendons run through
# continuously (no disk spacing): Rucker & Webster's model, which the benchmark calls the
# Cosserat rod model.
name: rao2021_two_segment
backbone:
  length: 0.4            # m, two segments of 0.2 m
  outer_radius: 0.0007   # m, solid rod
  inner_radius: 0.0
  youngs_modulus: 54.0e9 # Pa (NiTi)
  poisson_ratio: 0.3
  n_nodes: 81            # 5 mm segments; a node on the termination at 0.2 m
  n_colloc: 4            # Chebyshev strain-solve points per segment (straight tendons: the
                         # strains are constant within a segment without load)
tendons:
  # segment 1: end at its last disk, σ = 0.2 m
  - {theta: [0.0],                 distance: [0.01], max_tension: 10.0, end: 0.2}
  - {theta: [2.0943951023931953],  distance: [0.01], max_tension: 10.0, end: 0.2}
  - {theta: [-2.0943951023931953], distance: [0.01], max_tension: 10.0, end: 0.2}
  # segment 2: to the tip, σ = 0.4 m
  - {theta: [-1.0471975511965976], distance: [0.01], max_tension: 10.0}
  - {theta: [1.0471975511965976],  distance: [0.01], max_tension: 10.0}
  - {theta: [3.141592653589793],   distance: [0.01], max_tension: 10.0}
insertion: {enabled: false}
rotation: {enabled: false}
