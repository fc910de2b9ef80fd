# An ablation line on the pleural wall: its start and heading are the context (issue 21: the task
# where the context acts nonlinearly). mesh: null uses the project's stand-in anatomy; a real
# segmentation is read as in pleural.yaml (mesh, mesh_scale, mesh_transform; start_point: null
# lets the task pick a reachable start).
task: ablation
robot: paper_pleural
protocol: {n_train: 40, n_test: 20, keyframes: 9}
mesh: null
mesh_scale: 1.0
mesh_transform: null
start_point: [0.0692, 0.0, 0.0586]   # the nominal start on the wall (m; snapped onto the surface)
location_spread: [0.03, 0.03]        # starts uniform in this square along the wall's tangent axes (m)
theta_range: [-3.141592653589793, 3.141592653589793]   # the heading (rad) in the wall's tangent plane
length: 0.03                         # the line (m)
demonstrator: {personas: {careful: 1, average: 1, hasty: 1}, clearance_barrier: 0.0}
