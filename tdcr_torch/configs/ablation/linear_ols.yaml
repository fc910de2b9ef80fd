# The control: the unpenalized affine fit (minimum-norm least squares, ridge with alpha = 0) on the
# ablation line, the model the line's nonlinear context defeats (tdcr experiments nonlinear).
#   tdcr fit --config configs/ablation/linear_ols.yaml
model:
  model:
    class_path: tdcr_torch.models.LinearRidge
    init_args: {alpha: 0.0}
data: {data_dir: data/ablation}
trainer:
  max_epochs: 1
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: ablation_linear_ols, default_hp_metric: false}
