"""Training: the training loop and its command line, the feature-cache precompute, the task check."""
