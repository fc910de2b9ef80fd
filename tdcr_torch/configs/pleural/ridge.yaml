# Linear ridge on the pleural task (closed form: solved once, one epoch).
#   tdcr fit --config configs/pleural/ridge.yaml      (or --config pleural/ridge from any folder)
model:
  model:
    class_path: tdcr_torch.models.LinearRidge
    init_args: {alpha: 0.01}   # the paper's value (and what tdcr sweep selects)
data: {data_dir: data/pleural}
trainer:
  max_epochs: 1
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: pleural_ridge, default_hp_metric: false}
