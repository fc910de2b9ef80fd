# Figure-eight on a plane (Huang et al. 2021, Sec. V-A). Units: metres, radians.
task: eight
robot: paper_plane
protocol: {n_train: 50, n_test: 50, keyframes: 9}
# The plane follows the paper_plane robot's reachable shell (tilted 0.9 rad from vertical);
# normal = width x height points towards the robot base.
plane:
  origin: [0.094, 0.0, 0.125]
  width: [0.0, -1.0, 0.0]
  height: [-0.6216099682706644, 0.0, 0.7833269096274834]
p_ref_size: [0.08, 0.04]     # start rectangle, width x height (m)
size_range: [0.01, 0.04]     # w, h ~ U(low, high) (m)
# demonstrators are drawn from this persona mix (tdcr_torch/demos/human.py); other fields: see
# tdcr_torch/demos/demonstrator.py (DemonstratorConfig)
demonstrator: {personas: {careful: 1, average: 1, hasty: 1}}
