"""Training the critic: the loop, its settings, loss, optimiser, run directory, validation, processes."""
