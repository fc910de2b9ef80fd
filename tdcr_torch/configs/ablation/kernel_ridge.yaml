# RBF kernel ridge on the ablation line (configs/tasks/ablation.yaml) (closed form: one epoch; the paper's gamma = 10, alpha = 0.01).
#   tdcr fit --config configs/ablation/kernel_ridge.yaml
model:
  model:
    class_path: tdcr_torch.models.RBFKernelRidge
    init_args: {alpha: 0.01, gamma: 10.0}
data: {data_dir: data/ablation}
trainer:
  max_epochs: 1
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: ablation_kernel_ridge, default_hp_metric: false}
