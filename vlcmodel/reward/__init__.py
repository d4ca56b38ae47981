"""Using a trained critic: the online reward of an episode, its gymnasium wrapper, scores of stored episodes."""
