# A diamond on the interior surface of a pleural space (Huang et al. 2021, Sec. V-C).
# mesh: null uses the project's deterministic stand-in anatomy (not patient data). For a real
# segmentation: mesh: path/to/pleura.stl, mesh_scale: 0.001 (3D Slicer exports mm),
# mesh_transform: [x, y, z, roll, pitch, yaw] or a 4x4 matrix into the robot base frame, and
# start_point: null lets the task pick a reachable start on the surface.
task: pleural
robot: paper_pleural
protocol: {n_train: 20, n_test: 10, keyframes: 9}
mesh: null
mesh_scale: 1.0
mesh_transform: null
start_point: [0.0692, 0.0, 0.0586]   # nominal start on the wall (m, s = 1; snapped onto the surface)
scale_range: [0.5, 1.5]
start_noise: 0.01            # m, per axis, before projecting onto the surface
half_diagonals: [0.015, 0.012]
# demonstrators are drawn from this persona mix (tdcr_torch/demos/human.py); other fields: see
# tdcr_torch/demos/demonstrator.py (DemonstratorConfig)
# clearance_barrier (m): > 0 makes the demonstrator keep the body that far from the cavity wall
# where the redundancy allows (tdcr_torch/tasks/clearance.py): a surgeon does not push the
# instrument's body through the wall to place its tip
demonstrator: {personas: {careful: 1, average: 1, hasty: 1}, clearance_barrier: 0.002}
