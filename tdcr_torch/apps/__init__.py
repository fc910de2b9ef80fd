"""User-facing applications behind the ``tdcr`` commands: the pipeline, dataset summaries, evaluation,
sweeps and the paper's experiments (the teleoperation recorder is :mod:`tdcr_torch.teleop`)."""
