# Linear ridge on the eight task (closed form: one epoch). tdcr fit --config configs/eight/ridge.yaml
model: {kind: ridge, alpha: 0.1}
data: {data_dir: data/eight}
trainer: {max_epochs: 1, logger: {class_path: lightning.pytorch.loggers.TensorBoardLogger, init_args: {save_dir: runs, name: eight_ridge, default_hp_metric: false}}}
