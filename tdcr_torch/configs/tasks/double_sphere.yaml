# A curve over two stacked, touching spheres (Huang et al. 2021, Sec. V-B). Units: metres, degrees
# for the curve's shape angles.
task: double_sphere
robot: paper_plane
protocol: {n_train: 20, n_test: 10, keyframes: 5}
patch:                       # p_ref is drawn from this 0.04 m x 0.04 m patch; its normal faces the robot
  origin: [0.11069, 0.0, 0.09954]
  width: [0.0, -1.0, 0.0]
  height: [-0.6216099682706644, 0.0, 0.7833269096274834]   # "vertical": sphere 2 sits on sphere 1 along this
patch_size: [0.04, 0.04]
radius_range: [0.01, 0.03]
start_elevation: 45.0        # deg: p_ref's elevation on sphere 1
sweep_azimuth: 50.0          # deg: sideways sweep on sphere 1
end_elevation: -15.0         # deg: the curve ends on sphere 2 at this elevation ...
end_azimuth: 90.0            # deg: ... and this azimuth (round its side)
# demonstrators are drawn from this persona mix (tdcr_torch/demos/human.py); other fields: see
# tdcr_torch/demos/demonstrator.py (DemonstratorConfig)
demonstrator: {personas: {careful: 1, average: 1, hasty: 1}}
