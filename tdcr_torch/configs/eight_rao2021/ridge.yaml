# Linear ridge on the eight placed for the two-segment benchmark robot (closed form, one epoch).
#   tdcr fit --config eight_rao2021/ridge
model:
  model:
    class_path: tdcr_torch.models.LinearRidge
    init_args: {alpha: 0.01}
data: {data_dir: data/eight_rao2021}
trainer:
  max_epochs: 1
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: eight_rao2021_ridge, default_hp_metric: false}
