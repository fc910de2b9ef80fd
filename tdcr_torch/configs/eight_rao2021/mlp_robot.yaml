# Trajectory network (2 x 128) on the eight of the two-segment benchmark robot, trained through the robot:
#   L = tip MSE + lambda_config * L_config + lambda_exec * L_exec     (tdcr_torch/training/robot_loss.py)
# L_config: the configurations the differentiable IK reaches from the predicted waypoints vs the
# demonstrations' recorded configurations at the keyframes (each variable by its range, beta wrapped);
# L_exec: |FK(IK(T')) - T|^2, the executed waypoints vs the demonstration (m^2, as the tip MSE).
#   tdcr fit --config eight_rao2021/mlp_robot
model:
  model:
    class_path: tdcr_torch.models.TrajectoryNetwork
    init_args: {depth: 2, width: 128, standardize: true}
  lr: 0.003
  executed_every_n_epochs: 100
  lambda_config: 1.0e-3
  lambda_exec: 1.0
  ik: {mode: implicit, warm_start: cache, tol: 1.0e-5, max_iter: 20, every_n_steps: 1, unreachable_tol: 1.0e-3}
data: {data_dir: data/eight_rao2021}
trainer:
  max_epochs: 400
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: eight_rao2021_mlp_robot, default_hp_metric: false}
