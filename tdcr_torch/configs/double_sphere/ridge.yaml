# Linear ridge on the double_sphere task (closed form: solved once, one epoch).
#   tdcr fit --config configs/double_sphere/ridge.yaml      (or --config double_sphere/ridge from any folder)
model:
  model:
    class_path: tdcr_torch.models.LinearRidge
    init_args: {alpha: 0.01}   # the paper's value (and what tdcr sweep selects)
data: {data_dir: data/double_sphere}
trainer:
  max_epochs: 1
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: double_sphere_ridge, default_hp_metric: false}
