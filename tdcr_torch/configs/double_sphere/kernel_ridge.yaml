# RBF kernel ridge on the double_sphere task (closed form: one epoch; the paper's gamma = 10, alpha = 0.01).
#   tdcr fit --config configs/double_sphere/kernel_ridge.yaml
model:
  model:
    class_path: tdcr_torch.models.RBFKernelRidge
    init_args: {alpha: 0.01, gamma: 10.0}
data: {data_dir: data/double_sphere}
trainer:
  max_epochs: 1
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: double_sphere_kernel_ridge, default_hp_metric: false}
