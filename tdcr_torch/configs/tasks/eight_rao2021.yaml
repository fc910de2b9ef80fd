# The figure-eight on the two-segment benchmark robot of Rao et al. 2021
# (configs/robots/rao2021_two_segment.yaml): the paper's eight task, placed in that robot's
# workspace. Units: metres, radians.
#   tdcr demos generate --task eight_rao2021 --protocol --out data/eight_rao2021
#   tdcr fit --config eight_rao2021/mlp
task: eight
robot: rao2021_two_segment
protocol: {n_train: 50, n_test: 50, keyframes: 9}
# The plane faces the base 0.345 m from it, 0.8 rad from the vertical towards +y (its normal,
# width x height, points at the base): inside the two-segment workspace, where the tip can move
# across it (a one-segment robot reaches only a shell). Every corner of the context box is
# reached by IK along the whole ideal curve (tests/test_multisegment.py).
plane:
  origin: [0.0, 0.24748785136033535, 0.24036381472477203]
  width: [-1.0, 0.0, 0.0]
  height: [0.0, 0.6967067093471654, -0.7173560908995228]
p_ref_size: [0.08, 0.04]     # start rectangle, width x height (m)
size_range: [0.01, 0.04]     # w, h ~ U(low, high) (m)
demonstrator: {personas: {careful: 1, average: 1, hasty: 1}}
