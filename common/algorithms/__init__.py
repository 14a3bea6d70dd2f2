"""Learning algorithms: each loss is a function of a batch and networks -> (loss, metrics)."""
