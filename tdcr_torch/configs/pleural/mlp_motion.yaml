# Trajectory network (2 x 128, as configs/pleural/mlp.yaml) trained for the whole motion and the body:
#   L = tip MSE + lambda_motion * L_motion + lambda_body * L_body      (tdcr_torch/training/robot_loss.py)
# L_motion: the path through the predicted waypoints, motion_points points in every segment,
# executed through the differentiable IK and FK, vs the demonstration's recorded path at the same
# arc-length fractions (m^2, as the tip MSE); L_body: the squared largest penetration of the
# backbone into the task's tissue at the IK's solutions, from 1 cm past the base to 5 mm before
# the tip (m^2). The weights are set a priori, not tuned on test contexts: 1 (the motion's points
# count as the waypoints do) and 100 (1 mm of the body in the tissue costs as much as 10 mm of
# tip error).
#   tdcr fit --config configs/pleural/mlp_motion.yaml
model:
  model:
    class_path: tdcr_torch.models.TrajectoryNetwork
    init_args: {depth: 2, width: 128, standardize: true}
  lr: 0.003
  executed_every_n_epochs: 100
  lambda_motion: 1.0
  lambda_body: 100.0
  motion_points: 2
  ik: {mode: implicit, warm_start: cache, tol: 1.0e-5, max_iter: 20, every_n_steps: 1, unreachable_tol: 1.0e-3}
data: {data_dir: data/pleural}
trainer:
  max_epochs: 400
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: pleural_mlp_motion, default_hp_metric: false}
