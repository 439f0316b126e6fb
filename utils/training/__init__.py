"""Training: an epoch and an evaluation pass, fitting with resume, several processes, evaluating a checkpoint."""
