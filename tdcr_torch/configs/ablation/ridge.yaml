# Linear ridge on the ablation line (configs/tasks/ablation.yaml) (closed form: solved once, one epoch).
#   tdcr fit --config configs/ablation/ridge.yaml      (or --config ablation/ridge from any folder)
model:
  model:
    class_path: tdcr_torch.models.LinearRidge
    init_args: {alpha: 0.01}   # the paper's value (and what tdcr sweep selects)
data: {data_dir: data/ablation}
trainer:
  max_epochs: 1
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: ablation_ridge, default_hp_metric: false}
