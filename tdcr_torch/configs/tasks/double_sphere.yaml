# A curve over two stacked, touching spheres (Huang et al. 2021, Sec. V-B). Units: metres, degrees
# for the curve's shape angles.
task: double_sphere
robot: paper_plane
protocol: {n_train: 20, n_test: 10, keyframes: 5}
patch:                       # p_ref is drawn from this 0.04 m x 0.04 m patch; its normal faces the robot
  # the issue-10 patch turned -66 deg about its normal and moved (7.5, -12.5) mm, so the body can
  # clear both spheres (tasks/double_sphere.py, reports/README.md deviations)
  origin: [0.1095914, -0.0144698, 0.1009244]
  width: [-0.5678690, -0.4067366, 0.7156047]
  height: [-0.2528316, 0.9135455, 0.3186078]   # "vertical": sphere 2 sits on sphere 1 along this
patch_size: [0.04, 0.04]
radius_range: [0.01, 0.03]
start_elevation: 45.0        # deg: p_ref's elevation on sphere 1
sweep_azimuth: 50.0          # deg: sideways sweep on sphere 1
end_elevation: -15.0         # deg: the curve ends on sphere 2 at this elevation ...
end_azimuth: 90.0            # deg: ... and this azimuth (round its side)
# demonstrators are drawn from this persona mix (tdcr_torch/demos/human.py); other fields: see
# tdcr_torch/demos/demonstrator.py (DemonstratorConfig)
# clearance_barrier: the demonstrator keeps the body 1 mm out of the spheres where the redundancy
# allows, as a person who sees the scene would (tdcr_torch/tasks/clearance.py)
demonstrator: {personas: {careful: 1, average: 1, hasty: 1}, clearance_barrier: 0.001}
