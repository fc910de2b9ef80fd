# Linear ridge on the pleural task (closed form: one epoch). tdcr fit --config configs/pleural/ridge.yaml
model: {kind: ridge, alpha: 0.1}
data: {data_dir: data/pleural}
trainer: {max_epochs: 1, logger: {class_path: lightning.pytorch.loggers.TensorBoardLogger, init_args: {save_dir: runs, name: pleural_ridge, default_hp_metric: false}}}
