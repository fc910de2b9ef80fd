# Trajectory network (ReLU MLP, the paper's best 2 x 128) on the ablation line (configs/tasks/ablation.yaml), Adam on the eq. 4 MSE.
#   tdcr fit --config configs/ablation/mlp.yaml
model:
  model:
    class_path: tdcr_torch.models.TrajectoryNetwork
    init_args: {depth: 2, width: 128, standardize: true}
  lr: 0.003
  executed_every_n_epochs: 100
data: {data_dir: data/ablation}
trainer:
  max_epochs: 400
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: ablation_mlp, default_hp_metric: false}
