# Trajectory network (the paper's 2 x 128 ReLU MLP) on the eight placed for the two-segment
# benchmark robot (configs/tasks/eight_rao2021.yaml):
#   tdcr demos generate --task eight_rao2021 --protocol --out data/eight_rao2021
#   tdcr fit --config eight_rao2021/mlp
#   tdcr plan --ckpt <the checkpoint> --context ...
model:
  model:
    class_path: tdcr_torch.models.TrajectoryNetwork
    init_args: {depth: 2, width: 128, standardize: true}
  lr: 0.003
  executed_every_n_epochs: 100
data: {data_dir: data/eight_rao2021}
trainer:
  max_epochs: 400
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: eight_rao2021_mlp, default_hp_metric: false}
