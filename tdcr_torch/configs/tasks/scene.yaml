# A scene task (tdcr_torch/tasks/scene.py): recorded demonstrations only, no ideal curve. This
# example: tracing over a nodule (a 2 cm sphere) in front of the paper_plane robot; the context
# is where the trace starts, where the nodule sits (an offset) and its size (a scale about its
# centre). Record it with `tdcr teleop --task scene` (or a copy of this file with your own
# environment: a segmented mesh with mesh_scale / mesh_transform, a plane, or spheres).
task: scene
robot: paper_plane
protocol: {n_train: 20, n_test: 5, keyframes: 9}
environment:
  spheres: [{center: [0.1242, -0.0274, 0.1052], radius: 0.02}]
fields:
  - {name: p_ref, size: 3, unit: m, low: [0.1066, -0.0175, 0.0979], high: [0.1126, -0.0115, 0.1039]}
  - {name: offset, size: 3, unit: m, low: [-0.003, -0.003, -0.003], high: [0.003, 0.003, 0.003]}
  - {name: s, size: 1, unit: "1", low: [0.9], high: [1.1]}
placement: {translate: offset, scale: s, about: [0.1242, -0.0274, 0.1052]}
start: p_ref
