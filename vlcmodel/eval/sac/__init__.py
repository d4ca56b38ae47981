"""SAC on Meta-World with the critic as reward: settings, agent, training envs, the run, the report over seeds."""
